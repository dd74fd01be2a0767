#!/usr/bin/env python3
"""Held-out evaluation of runtime weights on the episodes of a dataset folder.

Runs `hdvpd rollout --episode E --start S --horizon H --reconstruct` for every episode
of the dataset (and every start), reads each `rollout.jsonl` and aggregates the
project's metric convention (docs/model.md "Metrics"): per step, PSNR / SSIM of the
model and of the static baseline on workspace, moving-object and full-frame pixels;
reconstruction per camera on workspace pixels; in how many windows the model beats
static at each step; and object motion: per step, how far the objects that moved
really moved since the last input and how far the model moved their particles (the
rollout's "objects" log). With --object-oracle also the rollouts' object oracle (the
last input with each labelled object's particles moved rigidly by its true pose change:
what moving the objects is worth on the scores). Writes `summary.json` and `summary.md` into --output.

    python3 tools/heldout_eval.py --weights W --dataset data/generated/heldout \
        --output out/heldout [--starts 0,4] [--horizon 4] [--hdvpd target/release/hdvpd]

Standard library only (the runtime does the rendering and scoring).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys


def rollout(args, episode, start, out):
    log = os.path.join(out, "rollout.jsonl")
    if os.path.exists(log) and not args.force:
        # Reused only when written with the same diagnostics (else rerun).
        text = open(log).read()
        if (not args.object_oracle or '"object_oracle"' in text) and \
                args.features_carried == ('"positions_only":true' in text):
            return log
    cmd = [
        args.hdvpd, "rollout", "--weights", args.weights, "--episode", episode,
        "--start", str(start), "--horizon", str(args.horizon), "--reconstruct",
        "--threads", str(args.threads), "--output", out,
    ] + (["--object-oracle"] if args.object_oracle else []) \
      + (["--features-carried"] if args.features_carried else []) \
      + (["--particles", str(args.particles)] if args.particles else [])
    r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr}")
    return log


MOVED_M = 0.01


def norm(v):
    return sum(x * x for x in v) ** 0.5


def mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--output", required=True)
    ap.add_argument("--starts", default="0,4")
    ap.add_argument("--horizon", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--particles", type=int, default=0,
                    help="particles per state (default: the weights' own count)")
    ap.add_argument("--limit", type=int, default=0, help="first N episodes only")
    ap.add_argument("--hdvpd", default="target/release/hdvpd")
    ap.add_argument("--force", action="store_true", help="rerun existing rollouts")
    ap.add_argument("--features-carried", action="store_true",
                    help="diagnostic: render the predicted positions with the last input's features")
    ap.add_argument("--object-oracle", action="store_true",
                    help="also score the rollouts' object oracle (evaluation-only upper "
                         "baseline: labelled objects moved rigidly by their true pose change)")
    args = ap.parse_args()

    manifest = json.load(open(os.path.join(args.dataset, "manifest.json")))
    episodes = [e["file"] for e in manifest["episodes"]]
    if args.limit:
        episodes = episodes[: args.limit]
    starts = [int(s) for s in args.starts.split(",")]
    os.makedirs(args.output, exist_ok=True)

    windows = []
    for i, f in enumerate(episodes):
        name = os.path.splitext(os.path.basename(f))[0]
        for s in starts:
            out = os.path.join(args.output, "rollouts", f"{name}-s{s}")
            log = rollout(args, os.path.join(args.dataset, f), s, out)
            rows = [json.loads(line) for line in open(log)]
            windows.append({"episode": name, "start": s, "rows": rows})
            print(f"[{i + 1}/{len(episodes)}] {name} start {s}", file=sys.stderr, flush=True)

    def region(row, who, reg, key):
        r = row.get(who)
        return None if r is None else r[reg][key]

    def camera(row, cam, reg, key, who="model"):
        for c in row["cameras"]:
            if c["camera"] == cam:
                r = c.get(who)
                return None if r is None else r[reg][key]
        return None

    summary = {"weights": args.weights, "dataset": args.dataset, "starts": starts,
               "horizon": args.horizon, "windows": len(windows), "reconstruction": {},
               "steps": []}
    cams = sorted({c["camera"] for w in windows for c in w["rows"][0]["cameras"]})
    for cam in cams:
        summary["reconstruction"][f"camera{cam}"] = {
            k: mean([camera(r, cam, "workspace", k) for w in windows for r in w["rows"]
                     if r["kind"] == "input"]) for k in ("psnr", "ssim")}
    for h in range(args.horizon):
        st = {"step": f"t+{h + 1}"}
        for reg in ("workspace", "moving", "full"):
            for who in ("model", "static", "object_oracle"):
                for k in ("psnr", "ssim"):
                    vals = [region(w["rows"][2 + h], who, reg, k) for w in windows
                            if len(w["rows"]) > 2 + h]
                    st[f"{reg}_{who}_{k}"] = mean(vals)
            pairs = [(region(w["rows"][2 + h], "model", reg, "psnr"),
                      region(w["rows"][2 + h], "static", reg, "psnr"))
                     for w in windows if len(w["rows"]) > 2 + h]
            pairs = [(m, s) for m, s in pairs if m is not None and s is not None]
            st[f"{reg}_windows"] = len(pairs)
            st[f"{reg}_model_better"] = sum(m > s for m, s in pairs)
        # Per camera (where a change in the pooled score comes from).
        for cam in cams:
            for who in ("model", "static"):
                st[f"camera{cam}_workspace_{who}_psnr"] = mean(
                    [camera(w["rows"][2 + h], cam, "workspace", "psnr", who) for w in windows
                     if len(w["rows"]) > 2 + h])
        summary["steps"].append(st)

    # Object motion (rollout.jsonl "objects": each object's true displacement since the
    # last input and the median displacement of its particles picked at the last
    # input): objects that moved more than MOVED_M by this step, and the others.
    summary["objects"] = []
    for h in range(args.horizon):
        moved, still = [], []
        for w in windows:
            if len(w["rows"]) <= 2 + h:
                continue
            for o in w["rows"][2 + h].get("objects", []):
                if o["model_m"] is None:
                    continue
                t, m = o["true_m"], o["model_m"]
                (moved if norm(t) > MOVED_M else still).append((t, m))
        st = {"step": f"t+{h + 1}", "moved": len(moved), "still": len(still)}
        if moved:
            st["moved_true_cm"] = mean([100 * norm(t) for t, _ in moved])
            st["moved_model_cm"] = mean([100 * norm(m) for _, m in moved])
            st["moved_model_along_true_cm"] = mean(
                [100 * sum(a * b for a, b in zip(t, m)) / norm(t) for t, m in moved])
            st["moved_error_model_cm"] = mean(
                [100 * norm([a - b for a, b in zip(t, m)]) for t, m in moved])
            st["moved_error_static_cm"] = mean([100 * norm(t) for t, _ in moved])
            st["moved_model_better"] = sum(
                norm([a - b for a, b in zip(t, m)]) < norm(t) for t, m in moved)
        if still:
            st["still_model_cm"] = mean([100 * norm(m) for _, m in still])
        summary["objects"].append(st)

    with open(os.path.join(args.output, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    md = [f"{len(windows)} windows ({len(episodes)} episodes × starts {starts}), "
          f"horizon {args.horizon}, weights `{args.weights}`"
          + (f", {args.particles} particles" if args.particles else ""), "",
          "Reconstruction (input steps, workspace pixels): " + ", ".join(
              f"camera {c}: {fmt(v['psnr'])} dB / {fmt(v['ssim'], 3)}"
              for c, v in ((k[6:], v) for k, v in summary["reconstruction"].items())), "",
          "| step | workspace PSNR model / static | better in | workspace SSIM model / static "
          "| moving PSNR model / static | better in | full PSNR model / static |",
          "|---|---|---|---|---|---|---|"]
    for st in summary["steps"]:
        md.append(
            f"| {st['step']} | {fmt(st['workspace_model_psnr'])} / {fmt(st['workspace_static_psnr'])} "
            f"| {st['workspace_model_better']}/{st['workspace_windows']} "
            f"| {fmt(st['workspace_model_ssim'], 3)} / {fmt(st['workspace_static_ssim'], 3)} "
            f"| {fmt(st['moving_model_psnr'])} / {fmt(st['moving_static_psnr'])} "
            f"| {st['moving_model_better']}/{st['moving_windows']} "
            f"| {fmt(st['full_model_psnr'])} / {fmt(st['full_static_psnr'])} |")
    md += ["", "Per camera, workspace PSNR model / static:", "",
           "| step | " + " | ".join(f"camera {c}" for c in cams) + " |",
           "|---|" + "---|" * len(cams)]
    for st in summary["steps"]:
        md.append(f"| {st['step']} | " + " | ".join(
            f"{fmt(st[f'camera{c}_workspace_model_psnr'])} / {fmt(st[f'camera{c}_workspace_static_psnr'])}"
            for c in cams) + " |")
    if any(st["moved"] or st["still"] for st in summary["objects"]):
        md += ["", f"Object motion since the last input (objects that moved > {100 * MOVED_M:g} cm "
               "by that step; median displacement of the particles picked at the last input "
               "by the evaluation-only ids; static = no motion):", "",
               "| step | objects moved | true cm | model cm | model along true cm "
               "| error model / static cm | model closer in | objects still: model drift cm |",
               "|---|---|---|---|---|---|---|---|"]
        for st in summary["objects"]:
            if st["moved"]:
                md.append(
                    f"| {st['step']} | {st['moved']} | {fmt(st['moved_true_cm'])} "
                    f"| {fmt(st['moved_model_cm'])} | {fmt(st['moved_model_along_true_cm'])} "
                    f"| {fmt(st['moved_error_model_cm'])} / {fmt(st['moved_error_static_cm'])} "
                    f"| {st['moved_model_better']}/{st['moved']} "
                    f"| {fmt(st.get('still_model_cm'))} ({st['still']}) |")
            else:
                md.append(f"| {st['step']} | 0 | | | | | | {fmt(st.get('still_model_cm'))} ({st['still']}) |")
    if args.object_oracle:
        md += ["", "Object oracle (evaluation-only upper baseline: the last input with each "
               "labelled object's particles moved rigidly by its true pose change, the arm "
               "static), PSNR dB:", "",
               "| step | workspace model / static / oracle | moving model / static / oracle |",
               "|---|---|---|"]
        for st in summary["steps"]:
            md.append(
                f"| {st['step']} | {fmt(st['workspace_model_psnr'])} / {fmt(st['workspace_static_psnr'])} "
                f"/ {fmt(st['workspace_object_oracle_psnr'])} "
                f"| {fmt(st['moving_model_psnr'])} / {fmt(st['moving_static_psnr'])} "
                f"/ {fmt(st['moving_object_oracle_psnr'])} |")
    text = "\n".join(md) + "\n"
    with open(os.path.join(args.output, "summary.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
