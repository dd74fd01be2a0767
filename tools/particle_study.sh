#!/usr/bin/env bash
# Quality vs particles at the scale of this machine (docs/results.md "Quality vs
# particles"): every variant × particle count is trained from scratch on the same data
# for the same time budget (`budget_minutes`: CPU minutes over the cores the run uses,
# so other work on the machine does not shrink it), pinned to one core; then exported,
# evaluated on held-out episodes (tools/heldout_eval.py, on another core, while the next
# run trains) and its training memory (peak RSS) recorded. Resumable: a finished stage
# is skipped, an interrupted training run resumes from its latest checkpoint.
#
#   bash tools/particle_study.sh            # BUDGET=9 VARIANTS=... PARTICLES=... to change
#   python3 tools/particle_study_plot.py --runs trainer/runs/out/study \
#       --bench trainer/runs/out/study/bench.jsonl --output docs/results/study
set -euo pipefail
cd "$(dirname "$0")/.."

BUDGET=${BUDGET:-9}
VARIANTS=${VARIANTS:-"interlacer performer-pct gnn"}
PARTICLES=${PARTICLES:-"2048 8192 16384"}
TRAIN_CORE=${TRAIN_CORE:-1}
EVAL_CORE=${EVAL_CORE:-0}
DATA=${DATA:-data/generated/train2k}
HELDOUT=${HELDOUT:-data/generated/heldout}
OUT=${OUT:-trainer/runs/out/study}
CONFIGS=trainer/runs/study
TRAIN=${TRAIN:-target/release/hdvpd-train}
EXPORT=${EXPORT:-target/release/hdvpd-export}
HDVPD=${HDVPD:-target/release/hdvpd}
mkdir -p "$OUT" "$CONFIGS"

write_config() { # name variant particles
    cat > "$CONFIGS/$1.toml" <<EOF
# Quality-vs-particles study (tools/particle_study.sh): $2 at N $3, $BUDGET CPU minutes
# on one core, from scratch. Same data, seed and settings for every run of the study.
name = "$1"
out_dir = "$OUT/$1"
seed = 21
steps = 100000
batch = 2
predicted = 2
rays = 512
weight_decay = 1e-3
grad_clip = 0.01
checkpoint_every = 25
threads = 1
budget_minutes = $BUDGET

[schedule]
rates = [1e-3, 1e-3, 1e-3]
breakpoints = [100000, 100000]
reference_steps = 100000

[model]
preset = "small"
variant = "$2"
particles = $3
max_samples = 32

[data]
kind = "episodes"
dir = "$DATA"
split = "train"
stride = 1
EOF
}

evals=()
for n in $PARTICLES; do
    for v in $VARIANTS; do
        name="study-$v-$n"
        dir="$OUT/$name"
        mkdir -p "$dir"
        [ -f "$CONFIGS/$name.toml" ] || write_config "$name" "$v" "$n"
        if [ ! -f "$dir/trained" ]; then
            latest=$(ls "$dir"/"$name"-step*.safetensors 2>/dev/null | sort | tail -1 || true)
            resume=()
            [ -n "$latest" ] && resume=(--resume "$latest")
            echo "$(date +%T) train $name ${resume[*]}"
            taskset -c "$TRAIN_CORE" /usr/bin/time -f '%M' -o "$dir/peak_rss_kb" \
                "$TRAIN" train --config "$CONFIGS/$name.toml" --quiet "${resume[@]}"
            touch "$dir/trained"
        fi
        latest=$(ls "$dir"/"$name"-step*.safetensors | sort | tail -1)
        [ -f "$dir/weights.safetensors" ] ||
            "$EXPORT" convert --checkpoint "$latest" -o "$dir/weights.safetensors" --dtype f32 > "$dir/export.log"
        if [ ! -f "$dir/heldout/summary.json" ]; then
            echo "$(date +%T) eval $name (background)"
            taskset -c "$EVAL_CORE" python3 tools/heldout_eval.py --weights "$dir/weights.safetensors" \
                --dataset "$HELDOUT" --output "$dir/heldout" --starts 0 --threads 1 \
                --hdvpd "$HDVPD" > "$dir/eval.log" 2>&1 &
            evals+=($!)
        fi
    done
done
for p in "${evals[@]}"; do wait "$p"; done
# Panel (b): the runtime's dynamics step of each trained variant (2 threads, the
# machine otherwise idle by now) at the study's counts and beyond.
if [ ! -s "$OUT/bench.jsonl" ]; then
    for v in $VARIANTS; do
        w=$(ls "$OUT"/study-"$v"-*/weights.safetensors | head -1)
        "$HDVPD" bench --weights "$w" --particles "$(echo $PARTICLES | tr ' ' ','),32768,65536" \
            --threads 2 --steps 10 --json >> "$OUT/bench.jsonl.tmp"
    done
    mv "$OUT/bench.jsonl.tmp" "$OUT/bench.jsonl"
fi
echo "$(date +%T) study done"
