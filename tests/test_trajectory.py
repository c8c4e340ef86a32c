import numpy as np
import pytest

from el3dd_core.geometry.rotations import euler_to_6d
from el3dd_core.geometry.trajectory import gripper_state, keyposes, relative_targets, resample


def _segment():
    t = np.linspace(0, 1, 60)
    pos = np.stack([0.3 * t, 0.1 * np.sin(3 * t), 0.5 + 0.05 * t], axis=-1)
    pos[30:] += 0.05 * np.linspace(0, 1, 30)[:, None] ** 2  # a sharp change of direction at 30
    euler = np.stack([np.full(60, np.pi), np.zeros(60), np.pi / 2 + 0.5 * t], axis=-1)
    grip = np.ones(60, bool)
    grip[45:] = False
    return pos, euler, grip


def test_keyposes_include_gripper_change_and_last_frame():
    pos, _, grip = _segment()
    k = keyposes(pos, grip)
    assert k[-1] == 59 and 45 in k and 44 in k and 0 not in k
    assert np.all(np.diff(k) > 0)
    peaks = [x for x in k if x not in (44, 45, 59)]
    assert all(abs(a - b) >= 5 for a in peaks for b in peaks if a != b)


def _from_rest():
    """The desk expert's kind of segment: at rest, a smooth (cosine) 30-frame move, a settle, a grasp."""
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0, 1, 30))
    pos = np.concatenate([np.zeros((1, 3)), np.outer(s, [0.2, 0.05, -0.1]), np.tile([0.2, 0.05, -0.1], (19, 1))])
    grip = np.ones(len(pos), bool)
    grip[40:] = False
    return pos, grip


def test_keyposes_keep_the_min_gap_from_a_segment_that_starts_at_rest():
    """Without a gap from the start (``start="3dda"``, the default, as 3DDA) the first keypose is where
    the arm sets off (frame 1 or 2: the largest acceleration), so the sample observed at rest is
    trained to move a few millimetres; "gap" keeps acceleration keyposes 5 frames from the start.
    Gripper changes stay keyposes anywhere."""
    pos, grip = _from_rest()
    old = keyposes(pos, grip)
    np.testing.assert_array_equal(old, keyposes(pos, grip, start="3dda"))
    new = keyposes(pos, grip, start="gap")
    assert old[0] <= 2 and np.linalg.norm(pos[old[0]] - pos[0]) < 0.005
    assert new[0] >= 5 and np.linalg.norm(pos[new[0]] - pos[0]) > 0.05
    assert set(new) == set(old) - {k for k in old if k < 5}  # only the peaks near the start differ
    assert {39, 40, len(pos) - 1} <= set(new)
    grip_early = np.ones(len(pos), bool)
    grip_early[2:] = False
    assert {1, 2} <= set(keyposes(pos, grip_early, start="gap"))
    with pytest.raises(ValueError, match="keypose start"):
        keyposes(pos, grip, start="first")


def test_resample_ends_on_the_keypose():
    pos, euler, grip = _segment()
    xyz, mats, opens = resample(pos, euler, grip, 10, 40, 20)
    assert xyz.shape == (19, 3) and mats.shape == (19, 3, 3) and opens.shape == (19,)
    np.testing.assert_allclose(xyz[-1], pos[40], atol=1e-12)
    assert np.linalg.norm(xyz[0] - pos[10]) > 0  # the current pose is dropped
    xyz2, _, opens2 = resample(pos, euler, grip, 40, 50, 20)
    assert opens2[0] == 1 and opens2[-1] == 0


def test_relative_targets_are_translation_invariant():
    pos, euler, grip = _segment()
    xyz, _, _ = resample(pos, euler, grip, 0, 30)
    a, ra = relative_targets(xyz, euler[1:20], pos[0], euler[0])
    b, rb = relative_targets(xyz + 1.0, euler[1:20], pos[0] + 1.0, euler[0])
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(ra, rb)


def test_bad_range():
    pos, euler, grip = _segment()
    with pytest.raises(ValueError):
        resample(pos, euler, grip, 30, 30)


def test_gripper_state_is_pose_open_state_and_finger_width():
    robot_obs = np.array([0.1, -0.2, 0.5, 3.1, -0.1, 1.5, 0.036, *np.zeros(7), -1.0])
    st = gripper_state(robot_obs)
    assert st.shape == (11,) and st.dtype == np.float32
    np.testing.assert_allclose(st[:3], robot_obs[:3], rtol=1e-6)
    np.testing.assert_allclose(st[3:9], euler_to_6d(robot_obs[3:6]), rtol=1e-6, atol=1e-7)
    assert st[9] == 0.0 and st[10] == pytest.approx(0.45)  # closed (action -1), 36 mm of 80
    robot_obs[14] = 1.0
    assert gripper_state(robot_obs)[9] == 1.0
