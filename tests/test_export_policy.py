"""el3dd export-policy: a checkpoint's EMA or last weights as a policy folder equal to what train-ldm writes at
the end, from a run stopped early too, and the refusals (no EMA, an existing output, not a checkpoint)."""

import json
import shutil
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.training.export_policy import ExportError, export_policy
from el3dd_core.training.train_policy import TrainConfig, train

from conftest import TINY_POLICY


@pytest.fixture(scope="module")
def ema_run(desk_h5, tmp_path_factory):
    """4 steps with an EMA, a checkpoint every 2."""
    run = tmp_path_factory.mktemp("export") / "run"
    train(desk_h5, run, TrainConfig(steps=4, batch_size=2, checkpoint_every=2, val_every=0, val_fraction=0.0, seed=1,
                                    ema_decay=0.9), policy_config=PolicyConfig(**TINY_POLICY))
    return run


def _same_tensors(a, b) -> None:
    ta, tb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    assert set(ta) == set(tb)
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


@pytest.mark.parametrize("weights,final", [("ema", "final_ema"), ("last", "final")])
def test_the_last_checkpoint_exports_what_the_run_ended_with(ema_run, tmp_path, weights, final):
    info = export_policy(ema_run / "checkpoints" / "step_00000004", tmp_path / "p", weights)
    assert info["step"] == 4 and info["weights"] == weights
    _same_tensors(tmp_path / "p", ema_run / final)
    for name in ("config.json", "processor.json"):
        assert json.loads((tmp_path / "p" / name).read_text()) == json.loads((ema_run / final / name).read_text())
    assert json.loads((tmp_path / "p" / "export.json").read_text())["step"] == 4


def test_a_run_folder_means_its_latest_checkpoint(ema_run, tmp_path):
    assert export_policy(ema_run, tmp_path / "p")["step"] == 4


def test_an_intermediate_checkpoint_of_an_unfinished_run_loads_and_plans(ema_run, tmp_path, desk):
    """A run stopped before its end has no final folder: the checkpoint's own processor.json serves."""
    from el3dd_core.policy.inference import Policy

    stopped = tmp_path / "stopped"
    shutil.copytree(ema_run / "checkpoints", stopped / "checkpoints")
    info = export_policy(stopped / "checkpoints" / "step_00000002", tmp_path / "p", "ema")
    assert info["step"] == 2
    ema = load_file(str(stopped / "checkpoints" / "step_00000002" / "ema.safetensors"))
    exported = load_file(str(tmp_path / "p" / "model.safetensors"))
    assert all(torch.equal(exported[k], v) for k, v in ema.items())
    last = load_file(str(stopped / "checkpoints" / "step_00000002" / "model.safetensors"))
    assert any(not torch.equal(exported[k], last[k]) for k in ema)  # the average, not the last weights
    desk.reset()
    out = Policy.from_pretrained(tmp_path / "p").predict(desk.get_obs(("static", "gripper")), "open the drawer",
                                                         torch.Generator().manual_seed(0))
    assert out["xyz"].shape == (19, 3)


def test_refusals(ema_run, tiny_policy, tmp_path):
    with pytest.raises(ExportError, match="trained without the EMA"):
        export_policy(tiny_policy / "checkpoints" / "step_00000002", tmp_path / "a", "ema")
    (tmp_path / "taken").mkdir()
    with pytest.raises(ExportError, match="already exists"):
        export_policy(ema_run, tmp_path / "taken")
    with pytest.raises(ExportError, match="neither a train-ldm checkpoint"):
        export_policy(ema_run / "final", tmp_path / "b")
    with pytest.raises(ExportError, match="must be one of"):
        export_policy(ema_run, tmp_path / "c", "best")
    old = tmp_path / "old" / "checkpoints"  # a checkpoint from before processor.json was kept, its run unfinished
    shutil.copytree(ema_run / "checkpoints" / "step_00000002", old / "step_00000002")
    (old / "step_00000002" / "processor.json").unlink()
    with pytest.raises(ExportError, match="has no processor.json"):
        export_policy(old / "step_00000002", tmp_path / "d")
    broken = tmp_path / "broken" / "checkpoints"
    shutil.copytree(ema_run / "checkpoints" / "step_00000002", broken / "step_00000002")
    (broken / "step_00000002" / "trainer_state.json").write_text("{not json")
    with pytest.raises(ExportError, match="trainer_state.json: not a trainer state"):
        export_policy(broken / "step_00000002", tmp_path / "e")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "old", "taken"]  # nothing half-written


def test_cli_exports_and_reports_bad_input_in_one_line(ema_run, tmp_path):
    cmd = [sys.executable, "-m", "el3dd_cli.main", "export-policy"]
    r = subprocess.run(cmd + [str(ema_run / "checkpoints" / "step_00000002"), "--out", str(tmp_path / "p")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "step 2" in r.stderr and (tmp_path / "p" / "model.safetensors").exists()
    r = subprocess.run(cmd + [str(tmp_path / "nowhere"), "--out", str(tmp_path / "q")], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "no such folder" in lines[0] and "nowhere" in lines[0]
    assert not (tmp_path / "q").exists()
