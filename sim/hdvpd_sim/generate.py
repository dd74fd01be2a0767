"""Command line: generate a dataset folder (episodes + planning sets + manifest.json).

    MUJOCO_GL=egl sim/.venv/bin/python -m hdvpd_sim.generate OUT --push 100 --grasp 100 \
        --free 50 --planning-push 2 --planning-grasp 2 --workers 2 --seed 0

Episodes run in parallel worker processes (each with its own EGL context); the result
depends only on the arguments, not on the number of workers.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np
from tqdm import tqdm

from . import scene, tasks
from .episode import FORMAT_VERSION, nearest_arm, GENERATOR_VERSION, EpisodeRequest, simulate, write_episode


def _job(args):
    """Worker: one episode -> (relative file, summary, render seconds, frames)."""
    rel, out_dir, req_dict, spec_seed = args
    req = EpisodeRequest(**req_dict)
    spec = None
    if spec_seed is not None:  # planning set: every candidate shares one initial scene
        spec = planning_scene(spec_seed)
    t0 = time.perf_counter()
    tensors, meta, stats = simulate(req, spec)
    path = os.path.join(out_dir, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    size = write_episode(path, tensors, meta)
    summary = {
        "file": rel,
        "task": meta["task"],
        "seed": meta["seed"],
        "steps": meta["steps"],
        "plan": meta["plan"],
        "outcome": meta["outcome"],
        "bytes": size,
    }
    return summary, stats["render_seconds"], stats["frames"], time.perf_counter() - t0


def planning_scene(seed: int) -> scene.SceneSpec:
    """The one initial scene shared by all candidates of a planning set."""
    return scene.sample_scene(np.random.default_rng([seed, 0x5CE7E]))


def episode_seed(base: int, task: str, index: int) -> int:
    """Seed of one episode: independent of worker count and of the other tasks' counts."""
    tag = {"push": 1, "grasp": 2, "free": 3, "plan_push": 4, "plan_grasp": 5}[task]
    return int(np.random.SeedSequence([base, tag, index]).generate_state(1)[0])


def build_jobs(a) -> tuple[list, list]:
    jobs, planning = [], []
    size = {"height": a.height, "width": a.width}
    for task, count in (("push", a.push), ("grasp", a.grasp), ("free", a.free)):
        for i in range(count):
            req = {"seed": episode_seed(a.seed, task, i), "task": task, **size}
            jobs.append((f"episodes/{task}_{i:05d}.safetensors", a.out, req, None))
    for family, count in (("push", a.planning_push), ("grasp", a.planning_grasp)):
        for i in range(count):
            base = episode_seed(a.seed, f"plan_{family}", i)
            rng = np.random.default_rng([base, 0xA])
            spec = planning_scene(base)
            arm = nearest_arm(spec.box_pos if family == "push" else spec.can_pos)
            name = f"plan_{family}_{i:03d}"
            files = []
            if family == "push":
                cands = [
                    {"arm": arm, "distance": float(dist), "x_offset": 0.0}
                    for dist in tasks.PUSH_DISTANCES
                ]
            else:
                direction = float(rng.choice([-1.0, 1.0]))
                cands = [
                    {"arm": arm, "offset": float(off), "offset_dir": direction}
                    for off in tasks.GRASP_OFFSETS
                ]
            for k, params in enumerate(cands):
                rel = f"planning/{name}/candidate_{k:02d}.safetensors"
                req = {"seed": base, "task": family, "params": params, **size}
                jobs.append((rel, a.out, req, base))
                files.append(rel)
            planning.append({"name": name, "family": family, "seed": base, "candidates": files})
    return jobs, planning


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Generate simulated HD-VPD episodes (MuJoCo).")
    p.add_argument("out", help="dataset folder to create")
    p.add_argument("--push", type=int, default=0)
    p.add_argument("--grasp", type=int, default=0)
    p.add_argument("--free", type=int, default=0)
    p.add_argument("--planning-push", type=int, default=0, help="push planning sets (11 plans each)")
    p.add_argument("--planning-grasp", type=int, default=0, help="grasp planning sets (7 plans each)")
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)))
    a = p.parse_args(argv)
    counts = (a.push, a.grasp, a.free, a.planning_push, a.planning_grasp)
    if min(counts) < 0 or a.workers < 1 or not 0.0 <= a.val_fraction < 1.0:
        print("generate: counts must be >= 0, --workers >= 1, 0 <= --val-fraction < 1", file=sys.stderr)
        return 2
    if a.height <= 0 or a.width <= 0 or a.height % 8 or a.width % 8:
        print("generate: height and width must be multiples of 8 (the U-Net pools 3 times)", file=sys.stderr)
        return 2
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.makedirs(a.out, exist_ok=True)
    jobs, planning = build_jobs(a)
    if not jobs:
        print("generate: nothing to do (give --push/--grasp/--free/--planning-*)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results = {}
    render_s, frames = 0.0, 0
    log_path = os.path.join(a.out, "generate_log.jsonl")
    ctx = mp.get_context("spawn")  # fresh processes: no GL state crosses a fork
    with open(log_path, "w") as log, ctx.Pool(a.workers) as pool:
        bar = tqdm(total=len(jobs), unit="ep", desc="episodes")
        for summary, rs, fr, secs in pool.imap_unordered(_job, jobs):
            results[summary["file"]] = summary
            render_s, frames = render_s + rs, frames + fr
            log.write(json.dumps({**summary, "seconds": round(secs, 3)}) + "\n")
            log.flush()
            bar.update(1)
        bar.close()
    wall = time.perf_counter() - t0
    episodes = [results[j[0]] for j in jobs if j[0].startswith("episodes/")]
    rng = np.random.default_rng([a.seed, 0x5B11])
    order = rng.permutation(len(episodes))
    n_val = int(round(len(episodes) * a.val_fraction))
    val = sorted(episodes[i]["file"] for i in order[:n_val])
    train = sorted(episodes[i]["file"] for i in order[n_val:])
    for ps in planning:
        ps["outcomes"] = [results[f]["outcome"] for f in ps["candidates"]]
        ps["plans"] = [results[f]["plan"] for f in ps["candidates"]]
    manifest = {
        "format": "hdvpd-dataset",
        "format_version": FORMAT_VERSION,
        "generator": GENERATOR_VERSION,
        "seed": a.seed,
        "height": a.height,
        "width": a.width,
        "steps": tasks.STEPS,
        "dt": 0.5,
        "cameras": list(scene.CAMERA_NAMES),
        "episodes": episodes,
        "splits": {"train": train, "val": val},
        "planning_sets": planning,
    }
    with open(os.path.join(a.out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    total_bytes = sum(r["bytes"] for r in results.values())
    print(
        f"generate: {len(jobs)} episodes in {wall:.1f} s = {len(jobs) / wall:.2f} episodes/s "
        f"({a.workers} workers), render {1000 * render_s / max(frames, 1):.1f} ms per camera frame "
        f"(rgb+depth+ids), {total_bytes / 1e6:.1f} MB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
