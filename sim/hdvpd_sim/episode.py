"""One episode: build the scene, run a scripted plan through the physics at 500 ms
per step, render both cameras at every step, and write one safetensors file."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np
from safetensors.numpy import save_file

from . import scene, tasks
from .robot import SKELETON_NAMES, Robot, camera_to_world, intrinsics

GENERATOR_VERSION = "hdvpd-sim 0.1.0"
FORMAT_VERSION = 1
DT = 0.5  # seconds per step
MOVE_FRACTION = 0.7  # joint targets ramp over the first 70% of a step, then hold
ROBOT_ID = 255  # per-pixel id of robot geoms; objects are 1..O, everything else 0
SUCCESS_LIFT = 0.05  # a grasp succeeds when the can ends >= 5 cm above its start


@dataclass
class EpisodeRequest:
    """Everything that determines an episode (same request -> same bytes)."""

    seed: int
    task: str  # "push" | "grasp" | "free"
    height: int = 120
    width: int = 160
    params: dict = field(default_factory=dict)  # plan params; drawn from seed if empty


def nearest_arm(xy) -> str:
    """The arm whose base is closer to a table point (the other may not reach it)."""
    return min(scene.ARM_NAMES, key=lambda a: abs(scene.ARM_BASES[a][1] - xy[1]))


def draw_params(task: str, spec: scene.SceneSpec, rng: np.random.Generator) -> dict:
    if task == "push":
        arm = nearest_arm(spec.box_pos)
        return {
            "arm": arm,
            "distance": float(rng.uniform(-0.125, 0.125)),
            "x_offset": float(rng.uniform(-0.01, 0.01)),
        }
    if task == "grasp":
        arm = nearest_arm(spec.can_pos)
        return {
            "arm": arm,
            "offset": float(rng.choice(tasks.GRASP_OFFSETS)),
            "offset_dir": float(rng.choice([-1.0, 1.0])),
        }
    if task == "free":
        return {}
    raise ValueError(f"unknown task {task!r} (push, grasp or free)")


def make_plan(task: str, spec: scene.SceneSpec, params: dict, rng) -> list[dict]:
    if task == "push":
        return tasks.push_plan(spec, params["arm"], params["distance"], params["x_offset"])
    if task == "grasp":
        return tasks.grasp_plan(spec, params["arm"], params["offset"], params["offset_dir"])
    return tasks.free_plan(rng)


class Cell:
    """A compiled scene with its renderer."""

    def __init__(self, spec: scene.SceneSpec, height: int, width: int):
        self.spec = spec
        self.model = mujoco.MjModel.from_xml_string(scene.build_mjcf(spec))
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.data = mujoco.MjData(self.model)
        self.robot = Robot(self.model)
        self.height, self.width = height, width
        self.renderer = mujoco.Renderer(self.model, height, width)
        self.cam_ids = [self.model.camera(n).id for n in scene.CAMERA_NAMES]
        self.object_names = spec.object_names()
        self.object_bodies = [self.model.body(n).id for n in self.object_names]
        # Geom id -> per-pixel label.
        m = self.model
        self.geom_label = np.zeros(m.ngeom + 1, np.uint8)  # last slot: background (-1)
        robot_bodies = {
            b for b in range(m.nbody) if m.body(b).name.startswith(scene.ARM_NAMES)
        }
        for g in range(m.ngeom):
            body = m.geom_bodyid[g]
            if body in robot_bodies:
                self.geom_label[g] = ROBOT_ID
            elif body in self.object_bodies:
                self.geom_label[g] = self.object_bodies.index(body) + 1
        self.render_seconds = 0.0
        self.frames = 0

    def close(self):
        self.renderer.close()

    def render(self, cam_id: int):
        t0 = time.perf_counter()
        r = self.renderer
        r.update_scene(self.data, camera=cam_id)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render().copy()
        r.disable_segmentation_rendering()
        self.render_seconds += time.perf_counter() - t0
        self.frames += 1
        geom = seg[..., 0].astype(np.int64)
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        geom = np.where(is_geom & (geom >= 0), geom, self.model.ngeom)
        ids = self.geom_label[geom]
        hit = geom < self.model.ngeom
        depth_mm = np.where(hit & np.isfinite(depth), np.round(depth * 1000.0), 0)
        depth_mm = np.clip(depth_mm, 0, 65535).astype(np.uint16)
        return rgb, depth_mm, ids


def _quat_to_yaw(q):
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def simulate(req: EpisodeRequest, spec: scene.SceneSpec | None = None):
    """Runs one episode; returns (tensors, metadata, timing stats). Timing stays out
    of the metadata so that a file depends only on the request."""
    rng = np.random.default_rng([req.seed, 0x5EED])
    spec = spec if spec is not None else scene.sample_scene(rng)
    params = dict(req.params) if req.params else draw_params(req.task, spec, rng)
    plan = make_plan(req.task, spec, params, rng)
    cell = Cell(spec, req.height, req.width)
    try:
        tensors, meta = _run(cell, req, params, plan)
        return tensors, meta, {"render_seconds": cell.render_seconds, "frames": cell.frames}
    finally:
        cell.close()


def _run(cell: Cell, req: EpisodeRequest, params: dict, plan: list[dict]):
    m, d, rob = cell.model, cell.data, cell.robot
    arms = scene.ARM_NAMES
    q_home = {}
    seed_q = np.array([0.0, 0.4, 0.0, 1.6, 0.0, 1.14, np.pi / 2])
    for arm in arms:
        d.qpos[rob.arm_qpos[arm]] = seed_q
    for arm in arms:
        h = tasks.home_target(arm)
        q_home[arm], _ = rob.solve_ik(d.qpos.copy(), arm, h.pos, h.rot, seed_q, iters=400)
        d.qpos[rob.arm_qpos[arm]] = q_home[arm]
        d.qpos[rob.finger_qpos[arm]] = h.finger
    cmd_q = {arm: q_home[arm].copy() for arm in arms}
    cmd_f = {arm: tasks.home_target(arm).finger for arm in arms}

    def apply_ctrl(alpha, prev_q):
        for arm in arms:
            d.ctrl[rob.arm_act[arm]] = prev_q[arm] + alpha * (cmd_q[arm] - prev_q[arm])
            d.ctrl[rob.finger_act[arm]] = cmd_f[arm]

    apply_ctrl(1.0, cmd_q)
    mujoco.mj_forward(m, d)
    n_sub = int(round(DT / m.opt.timestep))
    for _ in range(int(0.3 / m.opt.timestep)):  # let objects settle onto the mat
        mujoco.mj_step(m, d)

    T, C, H, W = tasks.STEPS, len(cell.cam_ids), req.height, req.width
    O = len(cell.object_names)
    out = {
        "rgb": np.zeros((T, C, H, W, 3), np.uint8),
        "depth": np.zeros((T, C, H, W), np.uint16),
        "object_ids": np.zeros((T, C, H, W), np.uint8),
        "extrinsics": np.zeros((T, C, 4, 4), np.float32),
        "skeleton": np.zeros((T, 26, 3), np.float32),
        "skeleton_target": np.zeros((T, 26, 3), np.float32),
        "joint_positions": np.zeros((T, 2, 7), np.float32),
        "joint_targets": np.zeros((T, 2, 7), np.float32),
        "gripper_opening": np.zeros((T, 2), np.float32),
        "gripper_target": np.zeros((T, 2), np.float32),
        "object_poses": np.zeros((T, O, 7), np.float32),
    }
    ik_residual = 0.0

    def record(t):
        mujoco.mj_forward(m, d)
        for c, cid in enumerate(cell.cam_ids):
            rgb, depth, ids = cell.render(cid)
            out["rgb"][t, c], out["depth"][t, c], out["object_ids"][t, c] = rgb, depth, ids
            out["extrinsics"][t, c] = camera_to_world(d, cid)
        out["skeleton"][t] = rob.skeleton(d)
        q_cmd = d.qpos.copy()
        for a, arm in enumerate(arms):
            q_cmd[rob.arm_qpos[arm]] = cmd_q[arm]
            q_cmd[rob.finger_qpos[arm]] = cmd_f[arm]
            out["joint_positions"][t, a] = d.qpos[rob.arm_qpos[arm]]
            out["joint_targets"][t, a] = cmd_q[arm]
            out["gripper_opening"][t, a] = rob.opening(d.qpos[rob.finger_qpos[arm]])
            out["gripper_target"][t, a] = rob.opening(np.array([cmd_f[arm]] * 2))
        out["skeleton_target"][t] = rob.skeleton_of(q_cmd)
        for o, b in enumerate(cell.object_bodies):
            out["object_poses"][t, o, :3] = d.xpos[b]
            out["object_poses"][t, o, 3:] = d.xquat[b]

    record(0)
    for t, step in enumerate(plan, start=1):
        prev_q = {arm: cmd_q[arm].copy() for arm in arms}
        for arm, target in step.items():
            if target is None:
                continue
            seed = d.qpos.copy()
            seed[rob.arm_qpos[arm]] = cmd_q[arm]
            q, res = rob.solve_ik(seed, arm, target.pos, target.rot, q_home[arm])
            ik_residual = max(ik_residual, res)
            cmd_q[arm] = q
            cmd_f[arm] = target.finger
        ramp = int(n_sub * MOVE_FRACTION)
        for k in range(n_sub):
            apply_ctrl(min(1.0, (k + 1) / ramp), prev_q)
            mujoco.mj_step(m, d)
        record(t)

    meta = _metadata(cell, req, params, out, ik_residual)
    out["intrinsics"] = np.stack(
        [intrinsics(m.cam_fovy[cid], H, W) for cid in cell.cam_ids]
    ).astype(np.float32)
    return out, meta


def _metadata(cell: Cell, req: EpisodeRequest, params: dict, out: dict, ik_residual: float):
    poses = out["object_poses"]
    outcome = {}
    box0, box1 = poses[0, 0], poses[-1, 0]
    outcome["box_displacement"] = [float(v) for v in (box1[:3] - box0[:3])]
    outcome["box_yaw_change"] = _quat_to_yaw(box1[3:]) - _quat_to_yaw(box0[3:])
    can_lift = float(poses[-1, 1, 2] - poses[0, 1, 2])
    outcome["can_lift_height"] = can_lift
    if req.task == "push":
        err = abs(outcome["box_displacement"][1] - params["distance"])
        outcome["push_error"] = err
        outcome["success"] = bool(err < 0.02)
    elif req.task == "grasp":
        outcome["success"] = bool(can_lift >= SUCCESS_LIFT)
    outcome["max_ik_residual"] = ik_residual
    return {
        "format": "hdvpd-episode",
        "format_version": FORMAT_VERSION,
        "generator": GENERATOR_VERSION,
        "task": req.task,
        "seed": req.seed,
        "plan": params,
        "outcome": outcome,
        "dt": DT,
        "steps": tasks.STEPS,
        "height": req.height,
        "width": req.width,
        "cameras": list(scene.CAMERA_NAMES),
        "objects": cell.object_names,
        "robot_id": ROBOT_ID,
        "depth_unit": "mm",
        "skeleton_names": list(SKELETON_NAMES),
        "arms": list(scene.ARM_NAMES),
        "scene": asdict(cell.spec),
    }


def write_episode(path: str, tensors: dict, meta: dict) -> int:
    """Writes tensors + metadata (JSON under key `hdvpd_episode`); returns bytes."""
    save_file(tensors, path, metadata={"hdvpd_episode": json.dumps(meta, sort_keys=True)})
    return os.path.getsize(path)
