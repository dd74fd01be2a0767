#!/usr/bin/env python3
"""Plan evaluation over many planning sets: `hdvpd plan` on each, one table, aggregates.

For every set (a dataset's `planning/*` folders, and any --set given), runs
`hdvpd plan --weights W --set S --output OUT/NAME` (skipped where OUT/NAME/plan.json
exists, unless --force), then prints per set the Spearman rank correlation between
predicted and true cost, the chosen plan's true error against the best candidate's
and against picking at random (the mean true error over the candidates), and per
family the aggregates: sets with positive ρ, mean ρ, mean errors, and for grasps how
often the chosen plan really lifts against the fraction of candidates that do.
Writes `summary.json` and `summary.md` into --output.

  python3 tools/plan_eval.py --weights W --dataset data/generated/plan-eval24 --output OUT
"""

import argparse
import glob
import json
import os
import statistics
import subprocess
import sys


def run_plan(args, set_dir, out):
    if os.path.exists(os.path.join(out, "plan.json")) and not args.force:
        return
    os.makedirs(out, exist_ok=True)
    cmd = [args.hdvpd, "plan", "--weights", args.weights, "--set", set_dir,
           "--output", out, "--threads", str(args.threads)]
    with open(out + ".log", "w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    if rc != 0:
        sys.exit(f"hdvpd plan failed on {set_dir} (rc {rc}); see {out}.log")


def fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--dataset", action="append", default=[],
                    help="a dataset folder; every set under its planning/ (repeatable)")
    ap.add_argument("--set", action="append", default=[], help="one planning set (repeatable)")
    ap.add_argument("--output", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--hdvpd", default="target/release/hdvpd")
    ap.add_argument("--force", action="store_true", help="rerun existing plans")
    args = ap.parse_args()

    sets = []
    for d in args.dataset:
        found = sorted(glob.glob(os.path.join(d, "planning", "*")))
        if not found:
            sys.exit(f"{d}: no planning/* sets")
        prefix = os.path.basename(os.path.normpath(d))
        sets += [(f"{prefix}/{os.path.basename(s)}", s) for s in found]
    for s in args.set:
        parent = os.path.basename(os.path.dirname(os.path.dirname(os.path.normpath(s))))
        sets.append((f"{parent}/{os.path.basename(os.path.normpath(s))}", s))
    if not sets:
        sys.exit("give --dataset or --set")

    rows = []
    for i, (name, s) in enumerate(sets):
        out = os.path.join(args.output, name.replace("/", "__"))
        run_plan(args, s, out)
        d = json.load(open(os.path.join(out, "plan.json")))
        cand = d["rows"]
        true_cost = [c["true_cost"] for c in cand]
        pred_cost = [c["predicted_cost"] for c in cand]
        # Unranked candidates (past a deadline) have rank null.
        chosen = min((c for c in cand if c["rank"] is not None), key=lambda c: c["rank"])
        row = {
            "set": name,
            "family": d["family"],
            "candidates": len(cand),
            "spearman": d["spearman"],
            "chosen_true_error": d["chosen_true_error"],
            "best_possible_true_error": d["best_possible_true_error"],
            "random_true_error": statistics.mean(true_cost),
            "predicted_cost_spread": max(pred_cost) - min(pred_cost),
            "true_cost_spread": max(true_cost) - min(true_cost),
            "success_agree": d["success_agreement"]["agree"],
            "success_of": d["success_agreement"]["of"],
        }
        if d["family"] == "grasp":
            row["chosen_true_success"] = bool(chosen["true_success"])
            row["candidates_true_success"] = sum(bool(c["true_success"]) for c in cand) / len(cand)
        rows.append(row)
        print(f"[{i + 1}/{len(sets)}] {name}: rho {fmt(d['spearman'])}", file=sys.stderr, flush=True)

    families = {}
    for fam in sorted({r["family"] for r in rows}):
        rs = [r for r in rows if r["family"] == fam]
        rho = [r["spearman"] for r in rs if r["spearman"] is not None]
        agg = {
            "sets": len(rs),
            "rho_positive": sum(x > 0 for x in rho),
            "rho_mean": statistics.mean(rho) if rho else None,
            "rho_median": statistics.median(rho) if rho else None,
            "chosen_true_error": statistics.mean(r["chosen_true_error"] for r in rs),
            "best_possible_true_error": statistics.mean(r["best_possible_true_error"] for r in rs),
            "random_true_error": statistics.mean(r["random_true_error"] for r in rs),
            "success_agree": sum(r["success_agree"] for r in rs),
            "success_of": sum(r["success_of"] for r in rs),
        }
        if fam == "grasp":
            agg["chosen_true_success"] = sum(r["chosen_true_success"] for r in rs)
            agg["candidates_true_success"] = statistics.mean(r["candidates_true_success"] for r in rs)
        families[fam] = agg

    summary = {"weights": args.weights, "sets": rows, "families": families}
    os.makedirs(args.output, exist_ok=True)
    json.dump(summary, open(os.path.join(args.output, "summary.json"), "w"), indent=1)

    md = [f"Plan evaluation of `{args.weights}` ({len(rows)} sets; errors in cm: the chosen "
          "plan's true error, the best candidate's, and the mean over the candidates = picking "
          "at random)", "",
          "| set | family | candidates | Spearman ρ | chosen / best / random error cm "
          "| predicted / true cost spread cm | success pred = true |",
          "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(
            f"| {r['set']} | {r['family']} | {r['candidates']} | {fmt(r['spearman'])} "
            f"| {fmt(100 * r['chosen_true_error'], 1)} / {fmt(100 * r['best_possible_true_error'], 1)} "
            f"/ {fmt(100 * r['random_true_error'], 1)} "
            f"| {fmt(100 * r['predicted_cost_spread'])} / {fmt(100 * r['true_cost_spread'], 1)} "
            f"| {r['success_agree']}/{r['success_of']} |")
    md += ["", "| family | sets | ρ > 0 | mean / median ρ | chosen / best / random error cm "
           "| success pred = true | chosen plan lifts (of sets) / candidates that lift |",
           "|---|---|---|---|---|---|---|"]
    for fam, a in families.items():
        lifts = (f"{a['chosen_true_success']}/{a['sets']} / {100 * a['candidates_true_success']:.0f} %"
                 if fam == "grasp" else "–")
        md.append(
            f"| {fam} | {a['sets']} | {a['rho_positive']}/{a['sets']} | {fmt(a['rho_mean'])} / "
            f"{fmt(a['rho_median'])} | {fmt(100 * a['chosen_true_error'], 1)} / "
            f"{fmt(100 * a['best_possible_true_error'], 1)} / {fmt(100 * a['random_true_error'], 1)} "
            f"| {a['success_agree']}/{a['success_of']} | {lifts} |")
    text = "\n".join(md) + "\n"
    open(os.path.join(args.output, "summary.md"), "w").write(text)
    print(text)


if __name__ == "__main__":
    main()
