"""3D Diffuser Actor's CALVIN data choices as options of el3dd's preprocessing, each pinned on hand-made cases.

The source is nickgkan/3d_diffuser_actor: ``utils/utils_with_calvin.py`` (``keypoint_discovery``,
``get_eef_velocity_from_trajectories``) for keyposes, ``datasets/utils.py`` (``TrajectoryInterpolator``)
for the resampling between keyposes. Expected values are worked out by hand in each test.
"""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from scipy.interpolate import CubicSpline, interp1d
from scipy.signal import argrelextrema
from scipy.spatial.transform import Rotation

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.data.preprocess import PreprocessConfig, preprocess
from el3dd_core.diffusion.losses import dda_loss
from el3dd_core.geometry.rotations import matrix_to_euler
from el3dd_core.geometry.trajectory import keyposes, resample, sample_targets


def _from_accelerations(acc: dict[int, float], frames: int, v0: float = 0.0) -> np.ndarray:
    """(frames, 3) positions along x whose second difference at frame t is ``acc.get(t, 0)`` and whose
    first step is ``v0``. Values are small dyadic numbers, so every difference is exact."""
    x = [0.0, v0]
    for t in range(1, frames - 1):
        x.append(2 * x[t] - x[t - 1] + acc.get(t, 0.0))
    return np.stack([x, np.zeros(frames), np.zeros(frames)], -1)


OPEN = np.ones(20, bool)


def test_a_bigger_peak_within_the_gap_keeps_the_earlier_one_under_3dda_and_itself_by_size():
    """Peaks at 4 (1), 7 (3), 10 (2), 15 (1), 20 frames. Every peak clears both thresholds (3DDA:
    the 5th largest of the 20 values, 0; by size: the 0.8 quantile of the 18 interior ones, 0.6).
    3DDA walks them in time order: 4 kept, 7 is 3 after it (dropped), 10 is 6 after 4 (kept), 15 is
    5 after 10 (kept). By size: 7 kept, 10 and 4 are 3 from it (dropped), 15 is 8 from it (kept)."""
    pos = _from_accelerations({4: 1.0, 7: 3.0, 10: 2.0, 15: 1.0}, 20)
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="3dda"), [4, 10, 15, 19])
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="largest-peaks"), [7, 15, 19])
    np.testing.assert_array_equal(keyposes(pos, OPEN), [7, 15, 19])  # the default is the by-size rule
    # With the gap from frame 0, 3DDA's walk starts after 0: 4 dropped, 7 kept, 10 dropped, 15 kept.
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="3dda", start="gap"), [7, 15, 19])
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="largest-peaks", start="gap"), [7, 15, 19])


def test_a_chain_of_peaks_3_frames_apart_keeps_every_other_one_under_3dda():
    """Peaks at 3 (1), 6 (2), 9 (1), 12 (2), 15 (1). Thresholds: 3DDA's 5th largest of 20 is 1, the
    by-size 0.8 quantile of the interior is 1: all pass. 3DDA: 3, 9, 15 (each 6 after the last kept).
    By size: 6 and 12 first (6 apart), then 3, 9 and 15 are each 3 from one of them."""
    pos = _from_accelerations({3: 1.0, 6: 2.0, 9: 1.0, 12: 2.0, 15: 1.0}, 20)
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="3dda"), [3, 9, 15, 19])
    np.testing.assert_array_equal(keyposes(pos, OPEN, rule="largest-peaks"), [6, 12, 19])


def test_3dda_gives_the_first_frame_the_first_step_so_a_start_in_motion_is_no_peak():
    """3DDA's acceleration of frame 0 is the first step |p1 - p0| (its velocities start at 0), the
    by-size rule's is 0. A segment moving at speed 1 from frame 0, with accelerations 0.5 at frame 1
    and 2 at frame 6 (12 frames): under 3DDA frame 1 (0.5) is not above frame 0 (1), so only 6 is a
    peak; by size frame 1 is a peak (above 0, and above the 0.1 threshold) 5 frames from 6: both kept."""
    pos = _from_accelerations({1: 0.5, 6: 2.0}, 12, v0=1.0)
    grip = np.ones(12, bool)
    np.testing.assert_array_equal(keyposes(pos, grip, rule="3dda"), [6, 11])
    np.testing.assert_array_equal(keyposes(pos, grip, rule="largest-peaks"), [1, 6, 11])


def test_a_plateau_is_no_peak_under_3dda():
    """Two equal accelerations at 5 and 6: 3DDA's peaks are strictly above both neighbours
    (``argrelextrema(A, np.greater)``), so neither is one; the by-size rule takes the first of them."""
    pos = _from_accelerations({5: 1.0, 6: 1.0, 12: 2.0}, 16)
    grip = np.ones(16, bool)
    np.testing.assert_array_equal(keyposes(pos, grip, rule="3dda"), [12, 15])
    np.testing.assert_array_equal(keyposes(pos, grip, rule="largest-peaks"), [5, 12, 15])


def test_the_threshold_is_taken_over_all_frames_under_3dda():
    """Peaks 1, 2, 3, 4 at frames 2, 5, 8, 11 (14 frames). 3DDA: the value at index int(14 * 0.2) = 2
    of all 14 sorted down, 2: frames 5, 8, 11 pass, 5 and 11 kept (8 is 3 after 5). By size: the 0.8
    quantile of the 12 interior values (8 zeros, 1, 2, 3, 4) is at 8.8, 1 + 0.8 = 1.8: the same three
    pass, 11 and then 5 (6 from 11) are kept."""
    pos = _from_accelerations({2: 1.0, 5: 2.0, 8: 3.0, 11: 4.0}, 14)
    grip = np.ones(14, bool)
    np.testing.assert_array_equal(keyposes(pos, grip, rule="3dda"), [5, 11, 13])
    np.testing.assert_array_equal(keyposes(pos, grip, rule="largest-peaks"), [5, 11, 13])
    # 30 % instead: 3DDA's index int(14 * 0.3) = 4, the 5th largest, 0; by size the 0.7 quantile,
    # 0.7: all four pass. 3DDA: 2, 8 (6 after 2). By size: 11, 5 (6 from 11); 8 and 2 are 3 from them.
    np.testing.assert_array_equal(keyposes(pos, grip, rule="3dda", top_fraction=0.3), [2, 8, 13])
    np.testing.assert_array_equal(keyposes(pos, grip, rule="largest-peaks", top_fraction=0.3), [5, 11, 13])


@pytest.mark.parametrize("rule", ["3dda", "largest-peaks"])
def test_gripper_changes_their_frame_before_and_the_last_frame_under_both_rules(rule):
    """No acceleration at all (a straight line at constant speed). The gripper closes at frame 1 and
    opens at 6: keyposes 1 (its frame before is frame 0, never one), 5, 6 and the last frame, 9."""
    pos = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], -1)
    grip = np.array([1, 0, 0, 0, 0, 0, 1, 1, 1, 1], bool)
    np.testing.assert_array_equal(keyposes(pos, grip, rule=rule), [1, 5, 6, 9])
    np.testing.assert_array_equal(keyposes(pos[:1], grip[:1], rule=rule), [0])
    np.testing.assert_array_equal(keyposes(pos[:2], grip[:2], rule=rule), [1])
    with pytest.raises(ValueError, match="keypose rule"):
        keyposes(pos, grip, rule="greedy")


def test_3dda_rule_is_peaks_by_argrelextrema_walked_in_time_order_on_random_segments():
    """The rule as 3DDA states it, written out with scipy's ``argrelextrema``: on random walks
    (rounded, so that ties and plateaus occur), the two agree on every segment."""
    rng = np.random.default_rng(0)
    for i in range(300):
        n = int(rng.integers(3, 70))
        pos = np.cumsum(rng.normal(size=(n, 3)), 0)
        if i % 2:
            pos = np.round(pos)
        grip = np.ones(n, bool)
        grip[int(rng.integers(0, n)):] = False
        a = np.zeros((n + 1, 3))
        a[1:n] = np.diff(pos, axis=0)
        a[n] = a[n - 1]
        acc = np.linalg.norm(np.diff(a, axis=0), axis=-1)
        peaks = argrelextrema(acc, np.greater)[0]
        peaks = peaks[acc[peaks] >= np.sort(acc)[::-1][int(n * 0.2)]]
        kept = []
        for t in peaks:
            if not kept or t - kept[-1] >= 5:
                kept.append(int(t))
        change = [t for t in range(1, n) if grip[t] != grip[t - 1]]
        want = sorted(set(kept) | set(change) | {t - 1 for t in change if t >= 2} | {n - 1})
        np.testing.assert_array_equal(keyposes(pos, grip, rule="3dda"), want)


# Resampling between keyposes (3DDA: ``TrajectoryInterpolator``, 20 points, the first dropped).

def test_linear_gripper_targets_are_fractional_between_a_change_s_two_frames():
    """4 frames open, open, closed, closed resampled to 7 points (every half frame), the first dropped:
    at 0.5, 1, 1.5, 2, 2.5, 3. Linear: 1, 1, 0.5, 0, 0, 0. Step: the first frame at or after each
    point: frames 1, 1, 2, 2, 3, 3 -> 1, 1, 0, 0, 0, 0."""
    pos = np.zeros((4, 3))
    euler = np.zeros((4, 3))
    grip = np.array([True, True, False, False])
    _, _, linear = resample(pos, euler, grip, 0, 3, 7, gripper="linear")
    np.testing.assert_allclose(linear, [1, 1, 0.5, 0, 0, 0])
    _, _, step = resample(pos, euler, grip, 0, 3, 7)
    np.testing.assert_array_equal(step, [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(step, resample(pos, euler, grip, 0, 3, 7, gripper="step")[2])
    # 3DDA's form: interp1d over [0, 1] at the same number of evenly spaced points
    np.testing.assert_allclose(linear, interp1d(np.linspace(0, 1, 4), grip.astype(float))(np.linspace(0, 1, 7))[1:])
    assert linear.dtype == np.float32
    with pytest.raises(ValueError, match="gripper interpolation"):
        resample(pos, euler, grip, 0, 3, 7, gripper="nearest")


def test_euler_spline_is_a_cubic_spline_through_each_angle():
    """Roll 0, 0.1, 0.4 at frames 0, 1, 2 (pitch and yaw 0): the not-a-knot cubic spline through three
    points is the parabola through them, 0.1 t^2; 5 points, the first dropped: t = 0.5, 1, 1.5, 2,
    roll 0.025, 0.1, 0.225, 0.4. Slerp turns about the same axis at a constant rate between frames:
    0.05 at t = 0.5 and 0.25 at t = 1.5."""
    pos = np.zeros((3, 3))
    euler = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.4, 0, 0]])
    grip = np.ones(3, bool)
    _, mats, _ = resample(pos, euler, grip, 0, 2, 5, rotation="euler-spline")
    np.testing.assert_allclose(matrix_to_euler(mats), [[0.025, 0, 0], [0.1, 0, 0], [0.225, 0, 0], [0.4, 0, 0]], atol=1e-12)
    _, slerp, _ = resample(pos, euler, grip, 0, 2, 5)
    np.testing.assert_allclose(matrix_to_euler(slerp), [[0.05, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [0.4, 0, 0]], atol=1e-12)
    np.testing.assert_array_equal(slerp, resample(pos, euler, grip, 0, 2, 5, rotation="slerp")[1])
    with pytest.raises(ValueError, match="rotation interpolation"):
        resample(pos, euler, grip, 0, 2, 5, rotation="squad")


def test_euler_spline_equals_scipy_s_cubic_spline_per_angle_over_3dda_s_unit_interval():
    """3DDA's interpolator splines each column over ``linspace(0, 1, frames)`` and evaluates it at
    ``linspace(0, 1, 20)``; el3dd's frame-numbered time is an affine change of it, which the spline
    does not see. Positions the same way."""
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(9, 3))
    euler = rng.uniform(-1.2, 1.2, size=(9, 3))
    grip = rng.random(9) > 0.5
    xyz, mats, opens = resample(pos, euler, grip, 2, 8, 20, gripper="linear", rotation="euler-spline")
    old, new = np.linspace(0, 1, 7), np.linspace(0, 1, 20)
    want_xyz = np.stack([CubicSpline(old, pos[2:9, i])(new) for i in range(3)], -1)[1:]
    want_euler = np.stack([CubicSpline(old, euler[2:9, i])(new) for i in range(3)], -1)[1:]
    np.testing.assert_allclose(xyz, want_xyz, atol=1e-12)
    np.testing.assert_allclose(mats, Rotation.from_euler("xyz", want_euler).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(opens, interp1d(old, grip[2:9].astype(float))(new)[1:], atol=1e-7)


def test_euler_spline_does_not_unwrap_the_angles_as_3dda_does_not():
    """Roll 3.1 then -3.1 (0.083 rad apart through pi): 3DDA splines the numbers, so half-way the roll
    is 0, half a turn from both frames; slerp stays within 0.05 rad of them."""
    pos = np.zeros((2, 3))
    euler = np.array([[3.1, 0, 0], [-3.1, 0, 0]])
    grip = np.ones(2, bool)
    _, spline, _ = resample(pos, euler, grip, 0, 1, 3, rotation="euler-spline")
    _, slerp, _ = resample(pos, euler, grip, 0, 1, 3)
    np.testing.assert_allclose(matrix_to_euler(spline[0]), [0, 0, 0], atol=1e-12)
    ends = Rotation.from_euler("xyz", euler)
    assert (Rotation.from_matrix(slerp[0]) * ends[0].inv()).magnitude() < 0.05
    assert (Rotation.from_matrix(spline[0]) * ends[0].inv()).magnitude() > 3.0


def test_sample_targets_pass_the_choices_on():
    """Open for frames 0-5, closed from 6; frames 2..9 at 5 points, the first dropped: 3.75, 5.5, 7.25, 9.
    Linear: 1, 0.5, 0, 0. Step: frames 4, 6, 8, 9: 1, 0, 0, 0."""
    rng = np.random.default_rng(5)
    robot = np.zeros((12, 15))
    robot[:, :3] = np.cumsum(rng.normal(size=(12, 3)) * 0.01, 0)
    robot[:, 3:6] = [np.pi - 0.2, 0.05, 1.0] + np.cumsum(rng.normal(size=(12, 3)) * 0.02, 0)
    robot[:, 14] = np.where(np.arange(12) < 6, 1.0, -1.0)
    tg = sample_targets(robot, 2, 9, 5, gripper_interpolation="linear", rotation_interpolation="euler-spline")
    np.testing.assert_allclose(tg["open"], [1, 0.5, 0, 0])
    xyz, _, _ = resample(robot[:, :3], robot[:, 3:6], robot[:, 14] > 0, 2, 9, 5, "linear", "euler-spline")
    np.testing.assert_allclose(tg["abs_xyz"], xyz)
    default = sample_targets(robot, 2, 9, 5)
    np.testing.assert_array_equal(default["open"], [1, 0, 0, 0])
    np.testing.assert_array_equal(default["abs_xyz"], tg["abs_xyz"])  # xyz is a cubic spline under both
    assert np.abs(default["trajectory"][:, 3:] - tg["trajectory"][:, 3:]).max() > 1e-6
    actions = np.concatenate([robot[:, :3], robot[:, 3:6], robot[:, 14:15]], 1)
    by_actions = sample_targets(robot, 2, 9, 5, actions, "actions", gripper_interpolation="linear")
    np.testing.assert_allclose(by_actions["open"], [1, 0.5, 0, 0])


def test_soft_gripper_targets_train_with_the_openness_loss():
    """BCE on logits takes fractional targets: the loss is finite, has gradients, and is least where
    the predicted probability equals the target."""
    target = torch.tensor([[1.0, 0.5, 0.0]])
    logits = torch.zeros(1, 3, requires_grad=True)
    zero = torch.zeros(1, 3)
    out = dda_loss(zero, zero, zero, zero, logits, target)
    out["loss"].backward()
    assert torch.isfinite(out["open"]) and logits.grad[0, 1].abs() < 1e-7 and logits.grad[0, 0] < 0 < logits.grad[0, 2]


# Preprocessing: the options are recorded, and a folder is never resumed with others.

THREE_DDA = dict(targets="states", keypose_rule="3dda", gripper_interpolation="linear", rotation_interpolation="euler-spline")


@pytest.fixture(scope="module")
def as_3dda(desk_data, tmp_path_factory):
    src = desk_data[0]
    dst = tmp_path_factory.mktemp("pre3dda")
    return src, dst, preprocess(src, dst, PreprocessConfig(**THREE_DDA))


def test_3dda_choices_are_recorded_and_give_3dda_s_keyposes_and_targets(as_3dda):
    src, dst, meta = as_3dda
    for k, v in THREE_DDA.items():
        assert meta[k] == v
    with h5py.File(dst / meta["files"][0], "r") as h:
        attrs = dict(h["targets"].attrs)
        assert (attrs["keypose_rule"], attrs["gripper_interpolation"], attrs["rotation_interpolation"]) == \
            ("3dda", "linear", "euler-spline")
        robot = h["robot_obs"][:]
        keys = h["keyposes"][:]
        np.testing.assert_array_equal(keys, keyposes(robot[:, :3], robot[:, 14] > 0, rule="3dda"))
        s, e = int(h["targets/start"][0]), int(h["targets/end"][0])
        want = sample_targets(robot, s, e, 20, gripper_interpolation="linear", rotation_interpolation="euler-spline")
        np.testing.assert_allclose(h["targets/trajectory"][0], want["trajectory"], atol=1e-6)
        np.testing.assert_allclose(h["targets/open"][0], want["open"], atol=1e-7)
    summary = json.loads(next((dst / ".segments").glob("*.json")).read_text())
    assert all(summary[k] == v for k, v in THREE_DDA.items())


def test_targets_computed_by_the_dataset_use_the_recorded_choices(as_3dda):
    """Samples whose targets are not stored (another ``num_poses`` here; off-keypose frames likewise)
    are computed with the folder's gripper and rotation interpolation, and fractional openness passes."""
    _, dst, _ = as_3dda
    ds = EpisodeDataset(dst, DatasetConfig(num_poses=9))
    opens = []
    for i in range(len(ds)):
        sample = ds[i]
        fi, s, e = ds.index[i]
        with h5py.File(dst / ds.files[fi], "r") as h:
            want = sample_targets(h["robot_obs"][:], s, e, 9, h["actions"][:], "states",
                                  gripper_interpolation="linear", rotation_interpolation="euler-spline")
        torch.testing.assert_close(sample["trajectory"], torch.from_numpy(want["trajectory"]).float())
        torch.testing.assert_close(sample["trajectory_open"][:, 0], torch.from_numpy(want["open"]).float())
        opens.append(sample["trajectory_open"])
    opens = torch.cat(opens)
    assert ((opens >= 0) & (opens <= 1)).all()


@pytest.mark.parametrize("option,value,flag", [
    ("keypose_rule", "largest-peaks", "--keypose-rule 3dda"),
    ("gripper_interpolation", "step", "--gripper-interpolation linear"),
    ("rotation_interpolation", "slerp", "--rotation-interpolation euler-spline"),
])
def test_resuming_with_another_choice_is_refused_by_name(as_3dda, option, value, flag):
    src, dst, _ = as_3dda
    with pytest.raises(DataError, match=f"holds data preprocessed with {flag}, not --"):
        preprocess(src, dst, PreprocessConfig(**{**THREE_DDA, option: value}))
    with pytest.raises(DataError, match=f"{flag.split()[0]} must be"):
        PreprocessConfig(**{option: "other"})


@pytest.mark.parametrize("flag", ["--keypose-rule", "--gripper-interpolation", "--rotation-interpolation"])
def test_the_cli_refuses_an_unknown_choice_in_one_line(desk_data, tmp_path, flag):
    from typer.testing import CliRunner

    from el3dd_cli.main import app

    res = CliRunner().invoke(app, ["preprocess", str(desk_data[0]), "--out", str(tmp_path / "x"), flag, "other",
                                   "--text-encoders", "none"])
    assert res.exit_code == 1 and f"{flag} must be" in res.output and "Traceback" not in res.output


def test_folders_from_before_the_choices_resume_as_the_default_and_refuse_3dda_s(desk_data, tmp_path):
    """The defaults are what preprocess did before the options existed: a folder whose meta and
    summaries lack them resumes with the defaults, and refuses each of 3DDA's choices."""
    src = desk_data[0]
    before = tmp_path / "before"
    meta = preprocess(src, before, PreprocessConfig())
    assert (meta["keypose_rule"], meta["gripper_interpolation"], meta["rotation_interpolation"]) == ("largest-peaks", "step", "slerp")
    with h5py.File(before / meta["files"][0], "r") as h:
        robot = h["robot_obs"][:]
        np.testing.assert_array_equal(h["keyposes"][:], keyposes(robot[:, :3], robot[:, 14] > 0, rule="largest-peaks"))
        assert set(np.unique(h["targets/open"][:])) <= {0.0, 1.0}
    for f in [before / "meta.json", *(before / ".segments").glob("*.json")]:
        old = json.loads(f.read_text())
        for k in ("keypose_rule", "gripper_interpolation", "rotation_interpolation"):
            old.pop(k)
        f.write_text(json.dumps(old))
    again = tmp_path / "again"
    shutil.copytree(before, again)
    assert preprocess(src, again, PreprocessConfig())["keypose_rule"] == "largest-peaks"
    for option, value, flag in (("keypose_rule", "3dda", "--keypose-rule largest-peaks"),
                                ("gripper_interpolation", "linear", "--gripper-interpolation step"),
                                ("rotation_interpolation", "euler-spline", "--rotation-interpolation slerp")):
        with pytest.raises(DataError, match=f"holds data preprocessed with {flag}, not"):
            preprocess(src, before, PreprocessConfig(**{option: value}))
    ds = EpisodeDataset(before, DatasetConfig(num_poses=9))  # meta without the fields: step and slerp
    assert ds.interpolation == {"gripper_interpolation": "step", "rotation_interpolation": "slerp"}
