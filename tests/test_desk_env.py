import numpy as np
import pytest

from el3dd_core.sim import cameras as C
from el3dd_core.sim import layout as L
from el3dd_core.sim.desk_env import ActionError, DeskEnv
from el3dd_core.tasks.symbolic import initial_states, state_to_scene_obs


def test_observation_layout_and_lazy_rendering(desk):
    obs = desk.reset()
    assert obs["rgb_obs"] == {} and obs["depth_obs"] == {}  # this env renders nothing by default
    assert obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (24,)
    obs = desk.get_obs(("static", "gripper"))
    assert obs["rgb_obs"]["rgb_static"].shape == (200, 200, 3) and obs["rgb_obs"]["rgb_static"].dtype == np.uint8
    assert obs["rgb_obs"]["rgb_gripper"].shape == (84, 84, 3)
    assert obs["depth_obs"]["depth_static"].shape == (200, 200) and obs["depth_obs"]["depth_static"].dtype == np.float32
    assert obs["depth_obs"]["depth_gripper"].shape == (84, 84)
    assert obs["cameras"]["static"]["intrinsics"][0, 0] == pytest.approx(1143.005, abs=1e-3)
    assert obs["cameras"]["gripper"]["intrinsics"][0, 0] == pytest.approx(54.7355, abs=1e-3)


def test_static_pose_matches_calvin():
    expected = np.array([[0.7232, -0.0303, 0.6899, 2.8715], [0.5141, 0.6906, -0.5087, -2.1666], [-0.4611, 0.7226, 0.515, 2.5552]])
    np.testing.assert_allclose(C.STATIC_T_WORLD_CAM[:3], expected, atol=2e-4)


def test_reset_reproduces_given_state(desk):
    state = initial_states()[17]
    robot_obs, scene_obs = state_to_scene_obs(state, L.DESK_SPOTS)
    first = desk.reset(robot_obs, scene_obs)
    for _ in range(20):
        desk.step(np.array([0.5, -0.3, 0.2, 0.0, 0.0, 0.3, -1.0]))
    moved = desk.get_obs()
    again = desk.reset(moved["robot_obs"], moved["scene_obs"])
    np.testing.assert_allclose(again["robot_obs"][:7], moved["robot_obs"][:7], atol=2e-3)
    np.testing.assert_allclose(again["robot_obs"][7:14], moved["robot_obs"][7:14], atol=1e-3)
    np.testing.assert_allclose(again["scene_obs"], moved["scene_obs"], atol=2e-3)
    np.testing.assert_allclose(first["scene_obs"][:6], scene_obs[:6], atol=1e-6)


def test_relative_action_moves_tcp(desk):
    obs = desk.reset()
    for _ in range(15):
        obs, _, _, _ = desk.step(np.array([1.0, 0, 0, 0, 0, 0, 1.0]))
    assert obs["robot_obs"][0] > desk.reset()["robot_obs"][0] + 0.1  # 15 x 2 cm requested


def test_absolute_action(desk):
    obs = desk.reset()
    target = obs["robot_obs"][:3] + [0.0, 0.05, -0.05]
    for _ in range(30):
        obs, _, _, _ = desk.step((target, obs["robot_obs"][3:6], (1,)))
    np.testing.assert_allclose(obs["robot_obs"][:3], target, atol=5e-3)


@pytest.mark.parametrize("action", [np.zeros(6), np.array([0, 0, 0, 0, 0, 0, 0.5]), np.array([2, 0, 0, 0, 0, 0, 1]),
                                    np.array([np.nan, 0, 0, 0, 0, 0, 1]), ((0, 0), (0, 0, 0), (1,))])
def test_bad_actions_are_rejected(desk, action):
    desk.reset()
    with pytest.raises(ActionError):
        desk.step(action)


def test_bad_scene_obs_is_rejected(desk):
    with pytest.raises(ValueError, match="scene_obs must have 24"):
        desk.reset(scene_obs=np.zeros(23))


def test_unknown_camera_is_rejected():
    with pytest.raises(ValueError, match="unknown camera"):
        DeskEnv(render=("tactile",))


def _distance_to_box(points, center, quat, half):
    import pybullet as pb

    rot = np.asarray(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
    local = (points - center) @ rot
    outside = np.maximum(np.abs(local) - np.asarray(half), 0.0)
    return np.linalg.norm(outside, axis=-1)


@pytest.mark.parametrize("camera", ["static", "gripper"])
def test_depth_backprojects_onto_blocks(desk, camera):
    """Pixels of each block, lifted to 3D with the stored intrinsics/extrinsics, land on that block."""
    import pybullet as pb

    desk.reset()  # neutral robot: both cameras see the red and blue blocks on the table
    obs = desk.get_obs((camera,))
    rgb, depth = obs["rgb_obs"][f"rgb_{camera}"].astype(int), obs["depth_obs"][f"depth_{camera}"]
    pts = C.backproject(depth, C.CAMERAS[camera], obs["cameras"][camera]["T_world_cam"])
    masks = {"red": (rgb[..., 0] > 150) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60),
             "blue": (rgb[..., 2] > 150) & (rgb[..., 0] < 60)}
    for color, mask in masks.items():
        assert mask.sum() > 3, f"{color} block not visible to the {camera} camera"
        pos, quat = pb.getBasePositionAndOrientation(desk.bodies.blocks[color], physicsClientId=desk.client)
        d = _distance_to_box(pts[mask], np.asarray(pos), quat, L.BLOCK_HALF_EXTENTS[color])
        assert np.median(d) < 0.005 and np.quantile(d, 0.9) < 0.01, (color, camera, np.median(d))


def test_camera_geometry_matches_pybullet():
    import pybullet as pb

    view = pb.computeViewMatrix(C.STATIC_LOOK_FROM, C.STATIC_LOOK_AT, C.STATIC_UP)
    np.testing.assert_allclose(C.STATIC_T_WORLD_CAM, C.view_to_pose(view), atol=1e-6)
    robot_obs = np.array(L.DESK_SPOTS.neutral_robot_obs)
    q = pb.getQuaternionFromEuler(robot_obs[3:6].tolist())
    np.testing.assert_allclose(C.tcp_pose(robot_obs[:3], robot_obs[3:6])[:3, :3],
                               np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3), atol=1e-9)


def test_preprocessing_geometry_needs_no_simulator():
    import subprocess
    import sys

    code = "import sys, el3dd_core.sim.cameras, el3dd_core.data.preprocess; assert 'pybullet' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_panda_is_drawn_with_its_collision_meshes(desk):
    """The CPU renderer's cost is per triangle: the ~100k-triangle visual meshes tripled frame time."""
    import os
    import pybullet as pb

    shapes = pb.getVisualShapeData(desk.bodies.robot, physicsClientId=desk.client)
    meshes = [s[4].decode() for s in shapes if s[2] == pb.GEOM_MESH]
    assert len(meshes) >= 8
    assert all("collision" in m and os.path.exists(m) for m in meshes), meshes
