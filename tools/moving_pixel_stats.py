#!/usr/bin/env python3
"""What the overhead camera's moving pixels are: robot, shadows or the pushed objects.

For every push episode of a dataset and every (last input, predicted step) pair of the
training windows (up to 4 steps ahead), takes the moving pixels of the static overhead
camera (target colour changed by > 0.1, the trainer's `moving_pixels`), optionally only
those whose depth changed by > --depth-change m (the trainer's `object_motion_pixels`),
and per clearance keeps those whose surface points at both steps lie farther than the
clearance from the robot's skeleton chain at both steps. Scores what is kept with the
evaluation-only ids (which the trainer's rule never reads): the share of object pixels,
of robot pixels, and how many of all moving object pixels survive.

    sim/.venv/bin/python tools/moving_pixel_stats.py data/generated/heldout \
        [--episodes 8] [--depth-change 0.01] [--clearances 0,0.05,0.07,0.08,0.09]

Needs numpy and safetensors (the sim venv has both).
"""

import argparse
import glob
import os

import numpy as np
from safetensors.numpy import load_file

# docs/data.md "The 26-point skeleton": one arm's chain (the other arm at +13).
SEGMENTS = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7), (7, 8),
            (8, 9), (8, 10), (8, 11), (8, 12)]
COLOR_THRESHOLD = 0.1   # model::MOTION_COLOR_THRESHOLD
MAX_DEPTH = 2.0         # the shipped encoder's max_depth
ROBOT_ID = 255


def chain_dist(p, sk):
    d = np.full(len(p), np.inf)
    for arm in range(2):
        for i, j in SEGMENTS:
            a, b = sk[13 * arm + i], sk[13 * arm + j]
            ab, ap = b - a, p - a[None]
            t = np.clip((ap @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
            d = np.minimum(d, np.linalg.norm(ap - t[:, None] * ab[None], axis=1))
    return d


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--episodes", type=int, default=8, help="first N push episodes")
    ap.add_argument("--depth-change", type=float, default=0.01,
                    help="0 = colour change only (plain motion rays)")
    ap.add_argument("--clearances", default="0,0.05,0.07,0.08,0.09")
    args = ap.parse_args()
    clearances = [float(c) for c in args.clearances.split(",")]
    files = sorted(glob.glob(os.path.join(args.dataset, "episodes", "push_*.safetensors")))
    files = files[: args.episodes]
    stats = {c: np.zeros(4) for c in clearances}
    cam = 0  # the overhead camera (static)
    for f in files:
        e = load_file(f)
        rgb, depth, K, ext, sk, ids = (e["rgb"], e["depth"], e["intrinsics"], e["extrinsics"],
                                       e["skeleton"], e["object_ids"])
        depth = depth.astype(np.float32) / (1000.0 if depth.dtype == np.uint16 else 1.0)
        T, _, H, W, _ = rgb.shape
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)

        def valid(s):
            z = depth[s, cam]
            return (z > 0) & (z <= MAX_DEPTH)

        def target(s):
            col = rgb[s, cam].astype(np.float32) / 255
            col[~valid(s)] = 1.0
            return col

        def points(s, mask):
            z = depth[s, cam]
            c = np.stack([(u - K[cam, 0, 2]) / K[cam, 0, 0] * z,
                          (v - K[cam, 1, 2]) / K[cam, 1, 1] * z, z], -1)
            m = ext[s, cam]
            return (c @ m[:3, :3].T + m[:3, 3])[mask], valid(s)[mask]

        for ref in range(1, T - 1):
            for t in range(ref + 1, min(ref + 5, T)):
                mv = np.abs(target(t) - target(ref)).max(-1) > COLOR_THRESHOLD
                if args.depth_change > 0:
                    zt, zr = depth[t, cam], depth[ref, cam]
                    vt, vr = valid(t), valid(ref)
                    mv &= np.where(vt & vr, np.abs(zt - zr) > args.depth_change, vt != vr)
                if not mv.any():
                    continue
                lab, lab_ref = ids[t, cam][mv], ids[ref, cam][mv]
                robot = (lab == ROBOT_ID) | (lab_ref == ROBOT_ID)
                obj = (((lab > 0) & (lab < ROBOT_ID)) | ((lab_ref > 0) & (lab_ref < ROBOT_ID))) & ~robot
                pts = [points(t, mv), points(ref, mv)]
                for cl in clearances:
                    keep = np.ones(int(mv.sum()), bool)
                    if cl > 0:
                        for p, ok in pts:
                            for s in (t, ref):
                                keep &= ~(ok & (chain_dist(p, sk[s]) <= cl))
                    stats[cl] += [keep.sum(), (keep & obj).sum(), (keep & robot).sum(), obj.sum()]
    print(f"{len(files)} push episodes of {args.dataset}, overhead camera, depth change "
          f"> {args.depth_change} m" if args.depth_change > 0 else
          f"{len(files)} push episodes of {args.dataset}, overhead camera, colour change only")
    for cl in clearances:
        k, o, r, total = stats[cl]
        k = max(k, 1)
        print(f"clearance {cl:.3f} m: {k:.0f} pixels kept; object {o / k:.1%}, robot {r / k:.1%}, "
              f"other {(k - o - r) / k:.1%}; of all moving object pixels kept {o / max(total, 1):.1%}")


if __name__ == "__main__":
    main()
