"""el3dd visualize: .rrd files read back with rerun's RrdReader (entities, timelines, counts)."""

import json
from collections import defaultdict

import pytest
from typer.testing import CliRunner

from el3dd_cli.main import app
from el3dd_core.visualization.rerun_log import VisualizeConfig, visualize
from el3dd_core.visualization.sources import SourceError, open_episode


def _read(path):
    from rerun.chunk import RrdReader

    rows, timelines = defaultdict(int), defaultdict(set)
    for chunk in RrdReader(str(path)).store().stream():
        rows[chunk.entity_path] += chunk.num_rows
        timelines[chunk.entity_path] |= set(chunk.timeline_names)
    return rows, timelines


@pytest.fixture(scope="module")
def episode_file(desk_h5):
    return sorted((desk_h5 / "episodes").glob("ann_*.h5"))[0]


def test_episode_logs_cameras_cloud_gripper_trajectory_and_state(episode_file, tmp_path):
    ep = open_episode(episode_file)
    stats = visualize(ep, VisualizeConfig(frames=(2, 7)), save=tmp_path / "e.rrd")
    rows, timelines = _read(tmp_path / "e.rrd")
    for entity in ("/world/cameras/static/image/rgb", "/world/cameras/gripper/image/depth", "/world/cameras/static",
                   "/world/cameras/gripper/image", "/world/points", "/world/gripper", "/world/ground_truth",
                   "/robot/tcp_z", "/robot/joint_7", "/scene/drawer"):
        assert rows[entity] == 5, entity
    assert rows["/instruction"] == 1 and "frame" in timelines["/world/points"]
    assert stats["frames"] == 5 and stats["points"] > 0 and stats["bytes_per_frame"] > 0
    assert not any(p.name.endswith(".tmp.rrd") for p in tmp_path.iterdir())


def test_decimation_keeps_fewer_points(episode_file, tmp_path):
    ep = open_episode(episode_file)
    coarse = visualize(ep, VisualizeConfig(frames=(0, 2), point_stride=4), save=tmp_path / "c.rrd")
    full = visualize(ep, VisualizeConfig(frames=(0, 2), point_stride=1), save=tmp_path / "f.rrd")
    assert 12 * coarse["points"] < full["points"] < 20 * coarse["points"]
    assert full["bytes"] > coarse["bytes"]


def test_policy_logs_every_denoising_step(episode_file, tiny_policy, tmp_path):
    from el3dd_core.policy.inference import Policy

    policy = Policy.from_pretrained(tiny_policy / "final")
    stats = visualize(open_episode(episode_file), VisualizeConfig(frames=(0, 3), predict_every=2), save=tmp_path / "p.rrd",
                      policy=policy)
    rows, timelines = _read(tmp_path / "p.rrd")
    steps = policy.model.cfg.inference_steps
    assert stats["predictions"] == 2
    assert rows["/world/prediction/denoising"] == 2 * steps
    assert "denoise_step" in timelines["/world/prediction/denoising"] and "frame" in timelines["/world/prediction/denoising"]
    assert rows["/world/prediction/plan"] == 2 and rows["/world/prediction/fps_tokens"] == 2
    assert "denoise_step" not in timelines["/world/prediction/plan"]


def test_calvin_split_and_recorded_chain(desk_data, tiny_policy, tmp_path, monkeypatch):
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    ep = open_episode(desk_data[0], episode=0)
    assert ep.kind == "calvin-split" and ep.num_frames > 10
    visualize(ep, VisualizeConfig(frames=(0, 3)), save=tmp_path / "s.rrd")
    assert _read(tmp_path / "s.rrd")[0]["/world/points"] == 3
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path / "cache"))
    evaluate(EvalConfig(policy=str(tiny_policy), chains=1, step_budget=21, inference_steps=2, record=(0,)), tmp_path / "ev")
    chain = open_episode(tmp_path / "ev" / "recordings" / "chain_0000.h5")
    assert chain.kind == "eval-chain" and chain.num_frames == 22 and len(chain.plans) == 2
    visualize(chain, VisualizeConfig(), save=tmp_path / "c.rrd")
    rows, _ = _read(tmp_path / "c.rrd")
    assert rows["/world/executed_plan"] == 2 and rows["/world/points"] == 22


def test_blueprint_is_saved(episode_file, tmp_path):
    from rerun.chunk import RrdReader

    visualize(open_episode(episode_file), VisualizeConfig(frames=(0, 1)), save=tmp_path / "b.rrd")
    assert len(RrdReader(str(tmp_path / "b.rrd")).blueprints()) == 1


@pytest.mark.parametrize("make,args,problem", [
    (lambda d: d / "meta.json", [], "not a readable h5"),
    (lambda d: d / "nope.h5", [], "no such file"),
    (lambda d: d, [], "not a CALVIN split folder"),
    ("episode", ["--frames", "0:9999"], "outside the episode"),
    ("episode", ["--frames", "x"], "--frames must look like"),
    ("episode", ["--episode", "2"], "--episode selects"),
    ("split", ["--episode", "99"], "outside 0.."),
    ("episode", ["--policy", "{tmp}"], "holds no el3dd policy"),
])
def test_cli_bad_input(make, args, problem, episode_file, desk_data, tmp_path):
    (tmp_path / "meta.json").write_text(json.dumps({}))
    src = {"episode": episode_file, "split": desk_data[0]}.get(make) if isinstance(make, str) else make(tmp_path)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    res = CliRunner().invoke(app, ["visualize", str(src), *args, "--save", str(tmp_path / "o.rrd")])
    assert res.exit_code == 1, res.output
    assert problem in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o.rrd").exists()


def test_non_el3dd_h5_is_refused(tmp_path):
    import h5py

    with h5py.File(tmp_path / "x.h5", "w") as h:
        h["a"] = [1]
    with pytest.raises(SourceError, match="not an el3dd episode"):
        open_episode(tmp_path / "x.h5")


def test_cli_writes_rrd(episode_file, tmp_path):
    res = CliRunner().invoke(app, ["visualize", str(episode_file), "--frames", "0:2", "--save", str(tmp_path / "o.rrd")])
    assert res.exit_code == 0, res.output
    assert "kB/frame" in res.output and (tmp_path / "o.rrd").exists()
