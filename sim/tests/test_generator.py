"""Generator tests: scene, kinematics, camera conventions, physics outcomes, format."""

import json

import mujoco
import numpy as np
import pytest
from safetensors import safe_open

from hdvpd_sim import episode, generate, robot, scene, tasks

H, W = 120, 160


@pytest.fixture(scope="module")
def push_episode():
    req = episode.EpisodeRequest(
        seed=7, task="push", params={"arm": "right", "distance": 0.1, "x_offset": 0.0}
    )
    return episode.simulate(req)


def test_scene_compiles_for_many_seeds():
    for seed in range(20):
        spec = scene.sample_scene(np.random.default_rng(seed))
        m = mujoco.MjModel.from_xml_string(scene.build_mjcf(spec))
        assert m.ncam == 2
        assert [m.camera(i).name for i in range(2)] == list(scene.CAMERA_NAMES)
        assert m.nu == 18  # 2 x (7 joints + 2 fingers)
        names = spec.object_names()
        assert names[:2] == ["box", "can"] and len(names) == len(set(names))


def test_ik_reaches_targets_within_a_millimetre():
    spec = scene.sample_scene(np.random.default_rng(3))
    m = mujoco.MjModel.from_xml_string(scene.build_mjcf(spec))
    rob = robot.Robot(m)
    q0 = np.zeros(m.nq)
    seed_q = np.array([0.0, 0.4, 0.0, 1.6, 0.0, 1.14, np.pi / 2])
    rng = np.random.default_rng(0)
    for arm in scene.ARM_NAMES:
        q0[rob.arm_qpos[arm]] = seed_q
        for _ in range(5):
            y_lo = 0.1 if arm == "right" else 0.4  # each arm's half of the mat
            pos = np.array([rng.uniform(0.15, 0.45), rng.uniform(y_lo, y_lo + 0.3), rng.uniform(0.03, 0.3)])
            q, res = rob.solve_ik(q0, arm, pos, robot.R_DOWN, seed_q, iters=400)
            assert res < 1e-3, (arm, pos, res)
            lo, hi = rob.limits[arm][:, 0], rob.limits[arm][:, 1]
            assert np.all(q >= lo) and np.all(q <= hi)


def test_skeleton_layout_matches_geometry():
    spec = scene.sample_scene(np.random.default_rng(1))
    m = mujoco.MjModel.from_xml_string(scene.build_mjcf(spec))
    d = mujoco.MjData(m)
    rob = robot.Robot(m)
    mujoco.mj_kinematics(m, d)
    sk = rob.skeleton(d)
    assert sk.shape == (26, 3) and len(robot.SKELETON_NAMES) == 26
    for a, arm in enumerate(scene.ARM_NAMES):
        o = a * robot.POINTS_PER_ARM
        # All joints at zero: a straight vertical arm with iiwa14 link offsets.
        bx, by = scene.ARM_BASES[arm]
        np.testing.assert_allclose(sk[o], [bx, by, -scene.MAT_THICKNESS], atol=1e-9)
        heights = np.cumsum(scene.IIWA14_OFFSETS[:7]) - scene.MAT_THICKNESS
        np.testing.assert_allclose(sk[o + 1 : o + 8, 2], heights, atol=1e-9)
        # Closed tip midway between the fingertips along the finger opening axis.
        np.testing.assert_allclose(sk[o + 11], (sk[o + 9] + sk[o + 10]) / 2, atol=1e-9)


def test_intrinsics_and_opencv_extrinsics_project_objects_onto_their_pixels(push_episode):
    tensors, meta, _ = push_episode
    K = tensors["intrinsics"]
    for t in (0, tasks.STEPS - 1):
        for c in range(2):
            ext = tensors["extrinsics"][t, c].astype(np.float64)
            R = ext[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
            assert np.linalg.det(R) > 0.999
            ids = tensors["object_ids"][t, c]
            depth = tensors["depth"][t, c].astype(np.float64) / 1000
            for o, name in enumerate(meta["objects"]):
                centre = tensors["object_poses"][t, o, :3].astype(np.float64)
                p_cam = R.T @ (centre - ext[:3, 3])
                if p_cam[2] <= 0.05:
                    continue
                u = K[c, 0, 0] * p_cam[0] / p_cam[2] + K[c, 0, 2]
                v = K[c, 1, 1] * p_cam[1] / p_cam[2] + K[c, 1, 2]
                ui, vi = int(np.floor(u)), int(np.floor(v))
                if not (2 <= ui < W - 2 and 2 <= vi < H - 2):
                    continue
                patch = ids[vi - 1 : vi + 2, ui - 1 : ui + 2]
                if (patch == episode.ROBOT_ID).any():
                    continue  # occluded by an arm
                # The object's centre projects onto the object, seen in front of its centre.
                assert (patch == o + 1).any(), (t, c, name)
                assert depth[vi, ui] < p_cam[2] + 1e-3


def test_push_moves_box_by_about_the_planned_distance(push_episode):
    _, meta, _ = push_episode
    disp = meta["outcome"]["box_displacement"]
    assert abs(disp[1] - 0.1) < 0.02, disp
    assert abs(disp[0]) < 0.02


@pytest.mark.parametrize("offset,lifted", [(0.0, True), (0.03, False)])
def test_grasp_centre_lifts_and_large_offset_misses(offset, lifted):
    req = episode.EpisodeRequest(
        seed=11, task="grasp", params={"arm": "left", "offset": offset, "offset_dir": 1.0}
    )
    _, meta, _ = episode.simulate(req)
    assert meta["outcome"]["success"] is lifted, meta["outcome"]
    if lifted:
        assert meta["outcome"]["can_lift_height"] > 0.1


def test_same_request_gives_identical_tensors():
    req = episode.EpisodeRequest(seed=5, task="free")
    a, ma, _ = episode.simulate(req)
    b, mb, _ = episode.simulate(req)
    assert ma == mb
    assert ma["outcome"]["max_ik_residual"] < 1e-3  # free targets stay within reach
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_large_resolution_renders():
    spec = scene.sample_scene(np.random.default_rng(2))
    cell = episode.Cell(spec, 480, 640)
    try:
        mujoco.mj_forward(cell.model, cell.data)
        rgb, depth, ids = cell.render(cell.cam_ids[0])
    finally:
        cell.close()
    assert rgb.shape == (480, 640, 3) and depth.shape == (480, 640) and ids.shape == (480, 640)
    assert depth.max() > 0 and (ids == 1).any()


def test_generate_writes_episodes_and_manifest(tmp_path):
    out = tmp_path / "ds"
    rc = generate.main([str(out), "--push", "1", "--free", "1", "--workers", "1", "--val-fraction", "0.5"])
    assert rc == 0
    man = json.loads((out / "manifest.json").read_text())
    files = [e["file"] for e in man["episodes"]]
    assert sorted(man["splits"]["train"] + man["splits"]["val"]) == sorted(files)
    with safe_open(str(out / files[0]), "np") as f:
        meta = json.loads(f.metadata()["hdvpd_episode"])
        assert f.get_tensor("rgb").shape == (tasks.STEPS, 2, H, W, 3)
        assert f.get_tensor("depth").dtype == np.uint16
        assert f.get_tensor("skeleton").shape == (tasks.STEPS, 26, 3)
        assert f.get_tensor("object_poses").shape[1] == len(meta["objects"])
    assert meta["task"] == "push" and meta["dt"] == 0.5


def test_episode_seeds_do_not_depend_on_other_counts():
    assert generate.episode_seed(0, "push", 3) == generate.episode_seed(0, "push", 3)
    assert generate.episode_seed(0, "push", 3) != generate.episode_seed(0, "grasp", 3)
    assert generate.episode_seed(0, "push", 3) != generate.episode_seed(1, "push", 3)


def test_planning_candidates_share_the_initial_state():
    args = generate.argparse.Namespace(
        out="unused", push=0, grasp=0, free=0, planning_push=1, planning_grasp=0,
        height=H, width=W, seed=3,
    )
    jobs, planning = generate.build_jobs(args)
    assert len(jobs) == len(tasks.PUSH_DISTANCES) == len(planning[0]["candidates"])
    firsts = []
    for rel, _, req, spec_seed in (jobs[0], jobs[-1]):  # -12.5 cm and +12.5 cm
        spec = generate.planning_scene(spec_seed)
        t, meta, _ = episode.simulate(episode.EpisodeRequest(**req), spec)
        firsts.append((t["rgb"][0], t["skeleton"][0], meta["outcome"]["box_displacement"][1]))
    assert np.array_equal(firsts[0][0], firsts[1][0])
    assert np.array_equal(firsts[0][1], firsts[1][1])
    assert firsts[0][2] < -0.08 and firsts[1][2] > 0.08  # pushed opposite ways


@pytest.mark.parametrize(
    "args",
    [["--push", "-1"], ["--push", "1", "--height", "100"], ["--push", "1", "--workers", "0"], []],
)
def test_generate_rejects_bad_arguments(tmp_path, args):
    assert generate.main([str(tmp_path / "ds"), *args]) == 2
