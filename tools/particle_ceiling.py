#!/usr/bin/env python3
"""How well can N particles represent a frame at all? (the density ceiling)

For held-out episodes, unprojects both cameras' workspace pixels (the encoder's
candidates, docs/model.md §2), draws N of them as the encoder does (uniform without
replacement over all cameras' candidates), gives every particle its pixel's true
colour, and colours each workspace pixel of each camera with the colour of the
particle nearest (in 3D) to that pixel's own unprojected point. The PSNR of that
image against the target on workspace pixels is an upper bound for any model that
reconstructs a frame from N such particles by a local rule (the renderer's kernels
are wider, so a learned model sits below it). If the bound is far above the model's
score, particle density is not what limits reconstruction.

    sim/.venv/bin/python tools/particle_ceiling.py data/generated/heldout \
        --particles 2048,16384 [--box -0.1,-0.1,-0.05,1.1,1.1,0.6] [--steps 0,4]
"""

import argparse
import glob
import json
import os

import numpy as np
from safetensors.numpy import load_file


def unproject(depth_m, K, c2w):
    h, w = depth_m.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth_m
    x = (u + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (v + 0.5 - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z, np.ones_like(z)], -1).reshape(-1, 4)
    return (cam @ c2w.T)[:, :3].reshape(h, w, 3)


def nearest(points, queries, chunk=256):
    """Index of the nearest point for every query (brute force, numpy only)."""
    pn = np.sum(points * points, axis=1)
    out = np.empty(len(queries), dtype=np.int64)
    for a in range(0, len(queries), chunk):
        q = queries[a:a + chunk]
        d2 = pn[None, :] - 2.0 * q @ points.T
        out[a:a + chunk] = np.argmin(d2, axis=1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--particles", default="2048,16384")
    ap.add_argument("--box", default="-0.1,-0.1,-0.05,1.1,1.1,0.6")
    ap.add_argument("--max-depth", type=float, default=2.0)
    ap.add_argument("--steps", default="0,4")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    box = np.array([float(v) for v in args.box.split(",")])
    lo, hi = box[:3], box[3:]
    ns = [int(v) for v in args.particles.split(",")]
    rng = np.random.default_rng(args.seed)
    files = sorted(glob.glob(os.path.join(args.dataset, "episodes", "*.safetensors")))
    per = {n: [[], []] for n in ns}
    cand_counts = []
    for f in files:
        ep = load_file(f)
        depth = ep["depth"].astype(np.float32)
        if ep["depth"].dtype == np.uint16:
            depth = depth / 1000.0
        for t in [int(s) for s in args.steps.split(",")]:
            if t >= depth.shape[0]:
                continue
            pts, cols, cams = [], [], []
            masks = []
            for c in range(depth.shape[1]):
                d = depth[t, c]
                p = unproject(d, ep["intrinsics"][c], ep["extrinsics"][t, c])
                valid = np.isfinite(d) & (d > 0) & (d <= args.max_depth)
                inside = valid & np.all((p >= lo) & (p <= hi), axis=-1)
                masks.append((p, inside))
                pts.append(p[inside])
                cols.append(ep["rgb"][t, c][inside].astype(np.float32) / 255.0)
                cams.append(np.full(inside.sum(), c))
            P = np.concatenate(pts)
            C = np.concatenate(cols)
            cand_counts.append(len(P))
            for n in ns:
                take = rng.choice(len(P), size=min(n, len(P)), replace=False)
                sel = P[take]
                for c, (p, inside) in enumerate(masks):
                    q = p[inside]
                    j = nearest(sel, q)
                    pred = C[take][j]
                    truth = ep["rgb"][t, c][inside].astype(np.float32) / 255.0
                    mse = max(float(np.mean((pred - truth) ** 2)), 1e-12)
                    per[n][c].append(10 * np.log10(1 / mse))
    out = {
        "episodes": len(files),
        "frames": len(cand_counts),
        "mean_candidates": float(np.mean(cand_counts)),
        "psnr_workspace": {
            str(n): {"overhead": float(np.mean(per[n][0])), "wrist": float(np.mean(per[n][1]))}
            for n in ns
        },
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
