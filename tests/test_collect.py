import json
import subprocess
import sys

import numpy as np
import pytest

from el3dd_core.data.collect import CollectConfig, CollectError, collect

CALVIN_KEYS = {
    "rgb_static": ((200, 200, 3), np.uint8), "rgb_gripper": ((84, 84, 3), np.uint8),
    "rgb_tactile": ((160, 120, 6), np.uint8), "depth_static": ((200, 200), np.float32),
    "depth_gripper": ((84, 84), np.float32), "depth_tactile": ((160, 120, 2), np.float32),
    "actions": ((7,), np.float64), "rel_actions": ((7,), np.float64),
    "robot_obs": ((15,), np.float64), "scene_obs": ((24,), np.float64),
}


@pytest.fixture(scope="module")
def dataset(desk_data):
    return desk_data


def test_calvin_layout(dataset):
    out, _, summary = dataset
    ranges = np.load(out / "ep_start_end_ids.npy")
    lens = np.load(out / "ep_lens.npy")
    assert ranges.shape == (2, 2) and list(lens) == list(ranges[:, 1] - ranges[:, 0] + 1)
    assert summary["frames"] == int(lens.sum())
    for fid in (ranges[0, 0], ranges[1, 1]):
        with np.load(out / f"episode_{fid:07d}.npz") as z:
            assert set(z.files) == set(CALVIN_KEYS)
            for k, (shape, dtype) in CALVIN_KEYS.items():
                assert z[k].shape == shape and z[k].dtype == dtype, k
            assert z["actions"][-1] in (-1, 1) and np.all(np.abs(z["rel_actions"]) <= 1)
    info = np.load(out / "scene_info.npy", allow_pickle=True).item()
    assert info == {"desk": [int(ranges[0, 0]), int(ranges[1, 1])]}
    ann = np.load(out / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    n = len(ann["language"]["ann"])
    assert n == summary["successful_subtasks"] == len(ann["language"]["task"]) == len(ann["info"]["indx"])
    assert ann["language"]["emb"].shape == (n, 1, 384)
    for start, end in ann["info"]["indx"]:
        assert any(a <= start <= end <= b for a, b in ranges)
    import yaml

    stats = yaml.safe_load((out / "statistics.yaml").read_text())
    assert len(stats["robot_obs"][0]["mean"]) == 15 and len(stats["act_min_bound"]) == 7
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["static"]["width"] == 200 and cams["gripper"]["fov"] == 75


def test_evaluation_sentences_never_in_data(dataset):
    from el3dd_core.tasks.instructions import EVAL_INSTRUCTIONS, TRAIN_INSTRUCTIONS, evaluation_sentences

    assert dataset[1].instructions == "desk"
    assert json.loads((dataset[0] / "collect.json").read_text())["instructions"] == "desk"
    calvin = evaluation_sentences("calvin")
    ann = np.load(dataset[0] / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    for sentence, task in zip(ann["language"]["ann"], ann["language"]["task"]):
        assert sentence != EVAL_INSTRUCTIONS[task] and sentence in TRAIN_INSTRUCTIONS[task] and sentence != calvin[task]


def test_calvin_training_sentences_by_default_on_the_same_frames(dataset, tmp_path):
    """The default annotates with CALVIN's training sentences; only the sentences differ from the desk set's."""
    from el3dd_core.tasks.instructions import evaluation_sentences, training_sentences

    out, desk_cfg, _ = dataset
    cfg = CollectConfig(episodes=1, seed=desk_cfg.seed, chain_length=desk_cfg.chain_length)
    assert cfg.instructions == "calvin"
    collect(tmp_path / "c", cfg)
    assert json.loads((tmp_path / "c" / "collect.json").read_text())["instructions"] == "calvin"
    train, val = training_sentences("calvin"), evaluation_sentences("calvin")
    meta = json.loads((tmp_path / "c" / ".episodes" / "ep_000000.json").read_text())
    assert meta["annotations"]
    for a in meta["annotations"]:
        assert a["ann"] in train[a["task"]] and a["ann"] != val[a["task"]]
    desk = json.loads((out / ".episodes" / "ep_000000.json").read_text())
    assert (meta["chain"], meta["end"]) == (desk["chain"], desk["end"])
    assert [a["indx"] for a in meta["annotations"]] == [a["indx"] for a in desk["annotations"]]
    with pytest.raises(CollectError, match="annotated with --instructions calvin .*resume with --instructions calvin"):
        collect(tmp_path / "c", CollectConfig(episodes=1, seed=desk_cfg.seed, chain_length=1, instructions="desk"))
    with pytest.raises(CollectError, match="annotated with --instructions desk"):  # the dataset fixture's
        collect(out, CollectConfig(episodes=2, seed=desk_cfg.seed, chain_length=1))
    manifest = json.loads((tmp_path / "c" / "collect.json").read_text())  # a manifest from before the option: desk
    del manifest["instructions"]
    (tmp_path / "c" / "collect.json").write_text(json.dumps(manifest))
    with pytest.raises(CollectError, match="annotated with --instructions desk"):
        collect(tmp_path / "c", cfg)
    with pytest.raises(CollectError, match="--instructions must be calvin or desk, got 'own'"):
        CollectConfig(episodes=1, instructions="own")


def test_resume_skips_finished_and_is_deterministic(dataset, tmp_path):
    out, cfg, summary = dataset
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("episode_*.npz")}
    again = collect(out, cfg)  # everything finished: nothing is re-recorded
    assert again == summary
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("episode_*.npz")} == before
    # An interrupted episode (frames but no marker) is redone and gives the same frames.
    (out / ".episodes" / "ep_000001.json").unlink()
    first = np.load(out / f"episode_{2000:07d}.npz")["robot_obs"]
    assert collect(out, cfg) == summary
    np.testing.assert_allclose(np.load(out / f"episode_{2000:07d}.npz")["robot_obs"], first)


def test_other_dataset_in_out_dir_is_refused(dataset):
    out, cfg, _ = dataset
    with pytest.raises(CollectError, match="different dataset"):
        collect(out, CollectConfig(episodes=2, seed=8, chain_length=1))


def test_cli_bad_input_is_one_line(tmp_path):
    (tmp_path / "x.txt").write_text("not a dataset")
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path), "--episodes", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "not empty" in lines[0] and str(tmp_path) in lines[0]
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path / "n"), "--episodes", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "--episodes" in r.stderr
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path / "n"), "--episodes", "1",
                        "--segment-end", "end"], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "--segment-end must be success, skill or motion" in lines[0]
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path / "n"), "--episodes", "1",
                        "--recoveries", "2"], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "--recoveries must be in 0..1" in lines[0]
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path / "n"), "--episodes", "1",
                        "--instructions", "paraphrases"], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "--instructions must be calvin or desk" in lines[0]
    for extra, problem in ((["--env", "gazebo"], "--env must be desk or calvin"),
                           (["--calvin-config", str(tmp_path)], "--calvin-config applies to --env calvin only")):
        r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(tmp_path / "n"), "--episodes", "1",
                            *extra], capture_output=True, text=True)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 1 and len(lines) == 1 and problem in lines[0], r.stderr
    assert not (tmp_path / "n").exists()


def test_skill_segments_run_past_success_on_the_same_frames(dataset, tmp_path):
    """--segment-end skill: the same episode, the same frames up to success, then the rest of the skill."""
    out, cfg, _ = dataset
    skill_cfg = CollectConfig(episodes=1, seed=cfg.seed, chain_length=cfg.chain_length, segment_end="skill")
    skill = collect(tmp_path / "skill", skill_cfg)
    assert skill["successful_subtasks"] == 1
    ann = {d: np.load(d / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
           for d in (out, tmp_path / "skill")}
    (s0, e0), (s1, e1) = ann[out]["info"]["indx"][0], ann[tmp_path / "skill"]["info"]["indx"][0]
    assert ann[out]["language"]["task"][0] == ann[tmp_path / "skill"]["language"]["task"][0]
    assert s0 == s1 and e1 > e0 + 5, (e0, e1)
    for fid in (s0, (s0 + e0) // 2, e0):
        a, b = (np.load(d / f"episode_{fid:07d}.npz") for d in (out, tmp_path / "skill"))
        np.testing.assert_array_equal(a["robot_obs"], b["robot_obs"])
        np.testing.assert_array_equal(a["actions"], b["actions"])
    assert json.loads((tmp_path / "skill" / "collect.json").read_text())["segment_end"] == "skill"
    with pytest.raises(CollectError, match="segment_end=skill"):
        collect(tmp_path / "skill", CollectConfig(episodes=1, seed=cfg.seed, chain_length=cfg.chain_length))
    with pytest.raises(CollectError, match="--segment-end"):
        CollectConfig(episodes=1, segment_end="end")


def test_recoveries_annotate_the_recovery_and_not_the_miss(dataset, tmp_path):
    """--recoveries 1: the same chain; the expert first closes on nothing 2-5 cm beside the grasp,
    and the annotation starts on that closed, empty gripper, so the miss is in no training segment."""
    out, cfg, _ = dataset
    rcfg = CollectConfig(episodes=1, seed=cfg.seed, chain_length=cfg.chain_length, recoveries=1.0)
    summary = collect(tmp_path / "rec", rcfg)
    assert summary["successful_subtasks"] == 1 and summary["recoveries"] == 1
    ann = {d: np.load(d / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
           for d in (out, tmp_path / "rec")}
    assert ann[out]["language"]["task"][0] == ann[tmp_path / "rec"]["language"]["task"][0] == "turn_off_lightbulb"
    (plain_start, _), (start, end) = ann[out]["info"]["indx"][0], ann[tmp_path / "rec"]["info"]["indx"][0]
    assert plain_start == 0 and start > 20 and end > start  # the miss: recorded, not annotated
    first = np.load(tmp_path / "rec" / f"episode_{start:07d}.npz")
    assert first["robot_obs"][14] == -1 and first["actions"][6] == 1  # closed on nothing, opening
    assert first["robot_obs"][6] < 0.01  # the fingers met: nothing between them

    def first_close(d, lo, hi):
        for fid in range(lo, hi + 1):
            z = np.load(d / f"episode_{fid:07d}.npz")
            if z["actions"][6] == -1:
                return z["actions"][:2]
        raise AssertionError("the expert never closed the gripper")

    miss = first_close(tmp_path / "rec", 0, start)
    grasp = first_close(out, plain_start, ann[out]["info"]["indx"][0][1])
    assert 0.018 < np.linalg.norm(miss - grasp) < 0.052, (miss, grasp)
    assert np.linalg.norm(first_close(tmp_path / "rec", start, end) - grasp) < 0.005  # then the real grasp
    assert json.loads((tmp_path / "rec" / "collect.json").read_text())["recoveries"] == 1.0
    with pytest.raises(CollectError, match="recoveries=1.0"):
        collect(tmp_path / "rec", CollectConfig(episodes=1, seed=cfg.seed, chain_length=cfg.chain_length))
    with pytest.raises(CollectError, match="--recoveries"):
        CollectConfig(episodes=1, recoveries=1.5)


@pytest.mark.parametrize("seed,task,scene_index", [(0, "push_blue_block_left", 12), (6, "close_drawer", 1)])
def test_motion_segments_run_to_the_end_of_the_tasks_motion(tmp_path, seed, task, scene_index):
    """--segment-end motion: past success to where the expert's motion comes to rest, no release or retreat;
    a push moves its block well past CALVIN's 0.10 m, a drawer slides on past the oracle's threshold."""
    ends = {}
    for mode in ("success", "motion", "skill"):
        cfg = CollectConfig(episodes=1, seed=seed, chain_length=1, segment_end=mode)
        assert collect(tmp_path / mode, cfg)["successful_subtasks"] == 1
        ann = np.load(tmp_path / mode / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
        assert ann["language"]["task"] == [task]
        ends[mode] = ann["info"]["indx"][0]
    (s0, e0), (s1, e1), (s2, e2) = ends["success"], ends["motion"], ends["skill"]
    assert s0 == s1 == s2 and e0 < e1 < e2, ends

    def scene(mode, fid):
        with np.load(tmp_path / mode / f"episode_{fid:07d}.npz") as z:
            return z["scene_obs"][scene_index], z["actions"]

    moved = abs(scene("motion", e1)[0] - scene("motion", s1)[0])
    if task.startswith("push_"):
        assert moved > 0.115, moved  # pushed 0.16 instead of 0.13: a margin past the 0.10 asked
        assert abs(scene("success", e0)[0] - scene("success", s0)[0]) < 0.11
    else:
        assert moved > abs(scene("success", e0)[0] - scene("success", s0)[0]) + 0.03, moved
    last, before = scene("motion", e1)[1], scene("motion", e1 - 1)[1]
    assert not np.array_equal(last, before)  # it ends on the motion's last step, not on a hold after it
    assert scene("motion", e1)[1][6] == -1.0  # no release: still closed on the knob, or closed to push
    if task == "close_drawer":
        assert scene("skill", e2)[1][6] == 1.0  # skill goes on to let go
