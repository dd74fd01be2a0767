"""Robot-side quantities of a compiled cell: joint indices, inverse kinematics (damped
least squares on MuJoCo's site Jacobians), the 26-point skeleton, and camera
intrinsics/extrinsics in the OpenCV convention."""

from __future__ import annotations

import mujoco
import numpy as np

from . import scene

# Skeleton points per arm, in this order (right arm = indices 0..12, left = 13..25).
SKELETON_POINTS = (
    "base",  # arm base on the table (link0 origin)
    "j1", "j2", "j3", "j4", "j5", "j6", "j7",  # joint anchors
    "gripper_base",  # palm centre
    "fingertip_a",  # bottom-face centre of finger a (local +y)
    "fingertip_b",  # bottom-face centre of finger b (local -y)
    "closed_tip",  # where the fingertips meet when the gripper is closed
    "wrist_side",  # palm centre + 6 cm along the gripper's local x
)  # fmt: skip
POINTS_PER_ARM = len(SKELETON_POINTS)
SKELETON_NAMES = tuple(f"{arm}_{p}" for arm in scene.ARM_NAMES for p in SKELETON_POINTS)
assert len(SKELETON_NAMES) == 26

# Gripper orientation for table-top work: approach straight down, fingers opening
# along world x (columns: the gripper's local x, y, z in world coordinates).
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Robot:
    """Index bookkeeping for both arms of one compiled model."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.arm_qpos = {}  # arm -> qpos addresses of j1..j7
        self.arm_dof = {}  # arm -> dof addresses of j1..j7
        self.finger_qpos = {}
        self.arm_act = {}
        self.finger_act = {}
        self.joint_ids = {}
        for arm in scene.ARM_NAMES:
            jids = [model.joint(f"{arm}_j{k}").id for k in range(1, 8)]
            self.joint_ids[arm] = jids
            self.arm_qpos[arm] = np.array([model.jnt_qposadr[j] for j in jids])
            self.arm_dof[arm] = np.array([model.jnt_dofadr[j] for j in jids])
            self.finger_qpos[arm] = np.array(
                [model.jnt_qposadr[model.joint(f"{arm}_finger_{s}").id] for s in "ab"]
            )
            self.arm_act[arm] = np.array([model.actuator(f"{arm}_j{k}").id for k in range(1, 8)])
            self.finger_act[arm] = np.array([model.actuator(f"{arm}_finger_{s}").id for s in "ab"])
        self.limits = {
            arm: model.jnt_range[self.joint_ids[arm]].copy() for arm in scene.ARM_NAMES
        }
        self.scratch = mujoco.MjData(model)

    # -- inverse kinematics -------------------------------------------------------
    def solve_ik(
        self,
        data_qpos: np.ndarray,
        arm: str,
        pos: np.ndarray,
        rot: np.ndarray,
        q_rest: np.ndarray,
        iters: int = 200,
        damping: float = 0.03,
    ) -> tuple[np.ndarray, float]:
        """Joint angles placing the arm's TCP site at `pos` with orientation `rot`
        (3x3, columns = site axes in world), starting from `data_qpos`. Returns
        (q, residual position error in m)."""
        m, d = self.model, self.scratch
        d.qpos[:] = data_qpos
        site = m.site(f"{arm}_tcp").id
        qa, da = self.arm_qpos[arm], self.arm_dof[arm]
        lo, hi = self.limits[arm][:, 0], self.limits[arm][:, 1]
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        err = np.zeros(6)
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            err[:3] = pos - d.site_xpos[site]
            r_now = d.site_xmat[site].reshape(3, 3)
            # Rotation error as an axis-angle vector in world coordinates.
            r_err = rot @ r_now.T
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, r_err.flatten())
            axis = np.zeros(3)
            mujoco.mju_quat2Vel(axis, quat, 1.0)
            err[3:] = axis * 0.5  # orientation weighted half as much as metres
            if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(axis) < 1e-3:
                break
            mujoco.mj_comPos(m, d)  # the Jacobian needs cdof
            mujoco.mj_jacSite(m, d, jacp, jacr, site)
            jac = np.vstack([jacp[:, da], 0.5 * jacr[:, da]])
            jjt = jac @ jac.T + damping**2 * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            # Null-space pull towards the rest posture keeps the elbow up.
            null = np.eye(7) - np.linalg.pinv(jac) @ jac
            dq += null @ (0.1 * (q_rest - d.qpos[qa]))
            step = np.linalg.norm(dq)
            if step > 0.2:
                dq *= 0.2 / step
            d.qpos[qa] = np.clip(d.qpos[qa] + dq, lo + 1e-3, hi - 1e-3)
        mujoco.mj_kinematics(m, d)
        return d.qpos[qa].copy(), float(np.linalg.norm(pos - d.site_xpos[site]))

    # -- skeleton -------------------------------------------------------------------
    def skeleton(self, data: mujoco.MjData) -> np.ndarray:
        """The 26 skeleton points [26, 3] (world, m) of a state whose kinematics are
        computed (after mj_forward / mj_kinematics)."""
        m = self.model
        out = np.zeros((26, 3))
        for a, arm in enumerate(scene.ARM_NAMES):
            o = a * POINTS_PER_ARM
            out[o] = data.xpos[m.body(f"{arm}_base").id]
            for k, j in enumerate(self.joint_ids[arm]):
                out[o + 1 + k] = data.xanchor[j]
            out[o + 8] = data.site_xpos[m.site(f"{arm}_palm_centre").id]
            out[o + 9] = data.site_xpos[m.site(f"{arm}_tip_a").id]
            out[o + 10] = data.site_xpos[m.site(f"{arm}_tip_b").id]
            out[o + 11] = data.site_xpos[m.site(f"{arm}_closed_tip").id]
            out[o + 12] = data.site_xpos[m.site(f"{arm}_wrist_side").id]
        return out

    def skeleton_of(self, qpos: np.ndarray) -> np.ndarray:
        """Skeleton of an arbitrary configuration (e.g. a commanded one)."""
        self.scratch.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.scratch)
        return self.skeleton(self.scratch)

    def opening(self, finger_q: np.ndarray) -> float:
        """Distance between the fingers' inner faces (m) for two slide positions."""
        return float(2 * (scene.FINGER_Y_CLOSED - scene.FINGER_HALF[1]) + finger_q.sum())


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """OpenCV K of a MuJoCo camera (square pixels, principal point at the image
    centre in the pixel-edge convention: pixel (u, v) covers [u, u+1) x [v, v+1))."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


# MuJoCo camera axes: x right, y up, looking down -z. OpenCV: x right, y down, z forward.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def camera_to_world(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """4x4 camera-to-world transform of a camera in the OpenCV convention."""
    t = np.eye(4)
    t[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ MJ_TO_CV
    t[:3, 3] = data.cam_xpos[cam_id]
    return t
