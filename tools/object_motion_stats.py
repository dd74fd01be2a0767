#!/usr/bin/env python3
"""How often objects move in a dataset's training windows (docs/results.md, "What the
data holds"): for every window of 2 inputs + K predicted steps (every start), the
largest displacement of any object between the last input and each predicted step,
from the episodes' evaluation-only `object_poses`. Plain Python (no numpy):

    python3 tools/object_motion_stats.py data/generated/train2k [--split train] [--predicted 4]
"""
import argparse
import json
import math
import os
import struct


def object_positions(path):
    """`object_poses[T, O, 7]` of an episode file as T lists of O (x, y, z)."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        meta = header["object_poses"]
        if meta["dtype"] != "F32":
            raise SystemExit(f"{path}: object_poses is {meta['dtype']}, not F32")
        t, o, _ = meta["shape"]
        a, b = meta["data_offsets"]
        f.seek(8 + n + a)
        v = struct.unpack(f"<{t * o * 7}f", f.read(b - a))
    return [[v[(s * o + i) * 7:(s * o + i) * 7 + 3] for i in range(o)] for s in range(t)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--split", default="train")
    ap.add_argument("--predicted", type=int, default=4)
    a = ap.parse_args()
    man = json.load(open(os.path.join(a.dataset, "manifest.json")))
    k = a.predicted
    rows = {}
    for rel in man["splits"][a.split]:
        task = os.path.basename(rel).split("_")[0]
        p = object_positions(os.path.join(a.dataset, rel))
        for s in range(len(p) - (2 + k) + 1):
            last = p[s + 1]
            moved = [
                max(math.dist(p[s + 1 + j][o], last[o]) for o in range(len(last)))
                for j in range(1, k + 1)
            ]
            r = rows.setdefault(task, [0, [0] * k, [0] * k])
            r[0] += 1
            for j, m in enumerate(moved):
                r[1][j] += m > 0.01
                r[2][j] += m > 0.03
    print(f"| task | windows | an object moved > 1 cm by t+1 … t+{k} | > 3 cm |")
    print("|---|---|---|---|")
    for task, (n, m1, m3) in sorted(rows.items()):
        pct = lambda v: " / ".join(f"{x / n:.0%}" for x in v)
        print(f"| {task} | {n} | {pct(m1)} | {pct(m3)} |")


if __name__ == "__main__":
    main()
