#!/usr/bin/env python3
"""Per-window object motion from `hdvpd-train validate --windows FILE`: for each checkpoint,
the windows binned by their true object displacement (RMS over the object particles and
predicted steps), with the mean error / displacement per bin and how many windows the
checkpoint moved closer than leaving the objects in place (error < displacement).

    python3 tools/window_motion.py FILE [--bins 0.005,0.02,0.05] [--markdown]
"""
import argparse
import collections
import json
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file")
    ap.add_argument("--bins", default="0.005,0.02,0.05",
                    help="bin edges of the true displacement, m (default 0.005,0.02,0.05)")
    args = ap.parse_args()
    edges = [float(v) for v in args.bins.split(",")]
    names = [f"< {edges[0] * 100:g} cm"] + [
        f"{a * 100:g}–{b * 100:g} cm" for a, b in zip(edges, edges[1:])] + [f"≥ {edges[-1] * 100:g} cm"]
    rows = collections.OrderedDict()
    with open(args.file) as f:
        for line in f:
            d = json.loads(line)
            m = d["window"].get("object_motion")
            if m is None:
                continue
            rows.setdefault(d["checkpoint"], []).append((d["window"]["index"], m))
    if not rows:
        sys.exit(f"{args.file}: no labelled windows")
    print("| checkpoint | " + " | ".join(f"{n}: windows, mean err / disp, closer than static" for n in names) + " | all: mean err / disp, closer |")
    print("|---|" + "---|" * (len(names) + 1))
    for ck, ws in rows.items():
        cells = []
        bins = [[] for _ in names]
        for _, m in ws:
            b = sum(m["displacement"] >= e for e in edges)
            bins[b].append(m)
        for ms in bins:
            if not ms:
                cells.append("—")
                continue
            err = sum(m["error"] for m in ms) / len(ms)
            disp = sum(m["displacement"] for m in ms) / len(ms)
            closer = sum(m["error"] < m["displacement"] for m in ms)
            cells.append(f"{len(ms)}: {err * 100:.2f} / {disp * 100:.2f} ({err / disp:.3f}), {closer}")
        # Mean error over mean displacement: a per-window ratio would be dominated by
        # the windows where almost nothing moves.
        err = sum(m["error"] for _, m in ws) / len(ws)
        disp = sum(m["displacement"] for _, m in ws) / len(ws)
        closer = sum(m["error"] < m["displacement"] for _, m in ws)
        name = ck.split("/")[-1]
        print(f"| {name} | " + " | ".join(cells) + f" | {err * 100:.2f} / {disp * 100:.2f} ({err / disp:.3f}), {closer}/{len(ws)} |")


if __name__ == "__main__":
    main()
