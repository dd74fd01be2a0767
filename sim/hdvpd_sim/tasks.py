"""Scripted motions as per-step Cartesian targets of the tool centre point (TCP).

A plan is a list over steps t = 1..T-1 of {arm: Target or None}; None keeps that arm's
last command. Every step lasts 500 ms. Step 0 is the settled initial state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import scene
from .robot import R_DOWN, yaw_rotation

STEPS = 10  # steps per episode (observations at t = 0..9, 500 ms apart)
PUSH_DISTANCES = tuple(float(v) + 0.0 for v in np.round(np.arange(-0.125, 0.12501, 0.025), 4))  # 11 plans
GRASP_OFFSETS = tuple(float(v) for v in np.round(np.arange(0.0, 0.03001, 0.005), 4))  # 7 plans
OPEN = scene.FINGER_TRAVEL  # finger slide command: fully open
CLOSED = 0.0


@dataclass
class Target:
    pos: np.ndarray
    rot: np.ndarray
    finger: float  # commanded slide per finger (m), 0 = closed


def home_target(arm: str) -> Target:
    bx, by = scene.ARM_BASES[arm]
    return Target(np.array([0.22, by + (0.08 if arm == "right" else -0.08), 0.35]), R_DOWN, OPEN / 2)


def _hold(arm: str) -> dict:
    return {arm: None}


def push_plan(spec: scene.SceneSpec, arm: str, distance: float, x_offset: float) -> list[dict]:
    """Closed gripper pushes the box along world y by `distance` (m, signed)."""
    bx, by = spec.box_pos
    hx, hy, _ = spec.box_half
    sign = 1.0 if distance >= 0 else -1.0
    extent_y = abs(np.cos(spec.box_yaw)) * hy + abs(np.sin(spec.box_yaw)) * hx
    contact_y = by - sign * (extent_y + scene.FINGER_HALF[0] + 0.002)
    gap = 0.03
    pre_y = contact_y - sign * gap
    x = bx + x_offset
    tcp_low = 0.012 + (scene.FINGERTIP_Z - scene.TCP_Z)  # fingertips 12 mm above the mat
    plan = [
        {arm: Target(np.array([x, pre_y, 0.20]), R_DOWN, CLOSED)},
        {arm: Target(np.array([x, pre_y, 0.10]), R_DOWN, CLOSED)},
        {arm: Target(np.array([x, pre_y, tcp_low]), R_DOWN, CLOSED)},
    ]
    travel = gap + abs(distance)
    for k in range(1, 5):
        y = pre_y + sign * travel * k / 4
        plan.append({arm: Target(np.array([x, y, tcp_low]), R_DOWN, CLOSED)})
    plan.append(_hold(arm))
    plan.append({arm: Target(np.array([x, pre_y + sign * travel, 0.15]), R_DOWN, CLOSED)})
    assert len(plan) == STEPS - 1
    return plan


def grasp_plan(spec: scene.SceneSpec, arm: str, offset: float, offset_dir: float) -> list[dict]:
    """Open, descend around the can with the fingers closing along world x at an
    offset along world y from the can's axis, close, lift."""
    cx, cy = spec.can_pos
    x, y = cx, cy + offset_dir * offset
    z_grasp = scene.CAN_HALF_HEIGHT * 2 - 0.05 + (scene.FINGERTIP_Z - scene.TCP_Z)
    plan = [
        {arm: Target(np.array([x, y, 0.30]), R_DOWN, OPEN)},
        {arm: Target(np.array([x, y, 0.20]), R_DOWN, OPEN)},
        {arm: Target(np.array([x, y, z_grasp]), R_DOWN, OPEN)},
        _hold(arm),
        {arm: Target(np.array([x, y, z_grasp]), R_DOWN, CLOSED)},
        _hold(arm),
        {arm: Target(np.array([x, y, z_grasp + 0.08]), R_DOWN, CLOSED)},
        {arm: Target(np.array([x, y, z_grasp + 0.18]), R_DOWN, CLOSED)},
        {arm: Target(np.array([x, y, z_grasp + 0.22]), R_DOWN, CLOSED)},
    ]
    assert len(plan) == STEPS - 1
    return plan


def free_plan(rng: np.random.Generator) -> list[dict]:
    """Both arms wander: bounded random TCP steps (<= 8 cm), yaw and gripper."""
    plan = []
    current = {arm: home_target(arm).pos.copy() for arm in scene.ARM_NAMES}
    yaw = {arm: 0.0 for arm in scene.ARM_NAMES}
    for _ in range(STEPS - 1):
        step = {}
        for arm in scene.ARM_NAMES:
            bx, by = scene.ARM_BASES[arm]
            p = current[arm] + rng.uniform(-0.08, 0.08, 3)
            p[0] = np.clip(p[0], 0.12, 0.5)
            p[1] = np.clip(p[1], max(0.02, by - 0.25), min(scene.MAT_Y - 0.02, by + 0.25))
            p[2] = np.clip(p[2], 0.12, 0.4)
            # Stay inside the arm's reach: horizontal 0.45-0.72 m from the base (nearer, the
            # elbow would pass its 120 deg limit).
            r = np.hypot(p[0] - bx, p[1] - by)
            scale = np.clip(r, 0.45, 0.72) / r
            p[0], p[1] = bx + (p[0] - bx) * scale, by + (p[1] - by) * scale
            yaw[arm] = float(np.clip(yaw[arm] + rng.uniform(-0.3, 0.3), -0.8, 0.8))
            current[arm] = p
            step[arm] = Target(p, yaw_rotation(yaw[arm]) @ R_DOWN, float(rng.uniform(0, OPEN)))
        plan.append(step)
    return plan
