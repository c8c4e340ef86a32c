"""``el3dd import-3dda``: a 3DDA checkpoint (``{"weight": state_dict}``, ``module.`` keys, as its DDP
training saves it) becomes a policy folder that ``el3dd evaluate`` runs; nothing in the file executes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from el3dd_cli.main import app

FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "3dda_conformance"
needs_fixture = pytest.mark.skipif(not (FIXTURE / "weights.safetensors").exists(),
                                   reason="3DDA conformance data not present (../shared/reference/3dda_conformance)")


@pytest.fixture(scope="module")
def dda_checkpoint(tmp_path_factory):
    """The conformance weights saved as 3DDA's training saves them."""
    from safetensors.torch import load_file

    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(FIXTURE / "weights.safetensors")).items()}
    path = tmp_path_factory.mktemp("dda") / "last.pth"
    torch.save({"weight": {f"module.{k}": v for k, v in state.items()}, "optimizer": {}, "iter": 600000,
                "best_loss": 0.1}, path)
    return path, state


def _stats(path: Path) -> Path:
    path.write_text("act_min_bound: [-0.43, -0.39, 0.33, -3.2, -0.9, -3.2, -1.0]\n"
                    "act_max_bound: [0.31, 0.03, 0.64, 3.2, 0.9, 3.2, 1.0]\n")
    return path


@needs_fixture
def test_imported_weights_are_3ddas_and_the_policy_evaluates_on_the_desk(dda_checkpoint, tmp_path):
    from el3dd_core.policy.modeling import DiffuserActor

    ckpt, state = dda_checkpoint
    out = tmp_path / "policy"
    r = CliRunner().invoke(app, ["import-3dda", str(ckpt), "--out", str(out), "--text-weights", "random",
                                 "--statistics", str(_stats(tmp_path / "statistics.yaml"))])
    assert r.exit_code == 0, r.output
    model = DiffuserActor.from_pretrained(out)
    own = model.state_dict()
    assert torch.equal(own["denoiser.traj_encoder.weight"], state["prediction_head.traj_encoder.weight"])
    assert torch.equal(own["encoder.fpn.lateral.res3.weight"], state["encoder.feature_pyramid.inner_blocks.2.0.weight"])
    assert torch.equal(own["encoder.trunk.visual.layer4.2.bn3.running_var"],
                       state["encoder.backbone.layer4.2.bn3.running_var"])
    assert model.cfg.layout == "3dda" and model.cfg.history == 1 and model.cfg.euler_convention == "intrinsic-xyz"
    proc = json.loads((out / "processor.json").read_text())
    assert proc["text_encoder"]["tokens"] == "3dda" and proc["crop"] == [20, 180]
    assert proc["action_bounds"] == {"min": [-0.43, -0.39, 0.33], "max": [0.31, 0.03, 0.64]}
    info = json.loads((out / "import.json").read_text())
    assert any(k.startswith("encoder.feature_pyramid.layer_blocks.4") for k in info["ignored"])
    # one chain on the desk, two plans of 19 poses
    r = CliRunner().invoke(app, ["evaluate", str(out), "--env", "desk", "--chains", "1", "--step-budget", "38",
                                 "--out", str(tmp_path / "eval"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert res["chains"] == 1 and res["errors"] == 0


@needs_fixture
def test_unknown_missing_and_misshapen_keys_are_listed(dda_checkpoint, tmp_path):
    from el3dd_core.policy.import_3dda import ImportError3DDA, import_3dda

    _, state = dda_checkpoint
    bad = dict(state)
    bad["prediction_head.extra_head.weight"] = torch.zeros(3)
    del bad["prediction_head.position_proj.bias"]
    bad["prediction_head.time_emb.1.weight"] = torch.zeros(5, 5)
    path = tmp_path / "bad.pth"
    torch.save({"weight": bad}, path)
    with pytest.raises(ImportError3DDA) as e:
        import_3dda(path, tmp_path / "p")
    msg = str(e.value)
    assert "prediction_head.extra_head.weight" in msg and "denoiser.position_proj.bias" in msg
    assert "prediction_head.time_emb.1.weight (5, 5)" in msg
    assert not (tmp_path / "p").exists()


class _Payload:
    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    payload = _Payload()
    payload.marker = tmp_path / "ran"
    torch.save({"weight": {"x": torch.zeros(1)}, "evil": payload}, tmp_path / "evil.pth")
    r = CliRunner().invoke(app, ["import-3dda", str(tmp_path / "evil.pth"), "--out", str(tmp_path / "p")])
    assert r.exit_code == 1
    assert "evil.pth: not a loadable torch checkpoint" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "ran").exists() and not (tmp_path / "p").exists()


def test_bad_inputs_get_one_line_errors(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["import-3dda", str(tmp_path / "none.pth"), "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and "none.pth: no such file" in r.output
    torch.save({"weight": {"encoder.x": torch.zeros(1)}}, tmp_path / "other.pth")
    r = runner.invoke(app, ["import-3dda", str(tmp_path / "other.pth"), "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and "not a 3DDA DiffuserActor state dict" in r.output
    (tmp_path / "stats.yaml").write_text("robot_obs: []\n")
    r = runner.invoke(app, ["import-3dda", str(tmp_path / "other.pth"), "--out", str(tmp_path / "p"),
                            "--statistics", str(tmp_path / "stats.yaml")])
    assert r.exit_code == 1 and "not a CALVIN statistics.yaml" in r.output
    (tmp_path / "p").mkdir()
    r = runner.invoke(app, ["import-3dda", str(tmp_path / "other.pth"), "--out", str(tmp_path / "p")])
    assert r.exit_code == 1 and "already exists" in r.output


def test_3dda_text_tokens_pad_the_sentence_with_a_full_stop_to_16_end_tokens():
    from el3dd_core.encoders.text import ClipTextEncoder

    enc = ClipTextEncoder("ViT-B-32", None, tokens="3dda")
    plain = ClipTextEncoder("ViT-B-32", None)
    plain.model = enc.model
    ids = enc._3dda_tokens(["open the drawer"])
    eot = int(ids[0, -1])
    n = int((ids[0] != eot).sum()) + 1  # start, the words and ".", the first end token
    assert ids.shape == (1, 16) and (ids[0, n:] == eot).all()
    feats, mask = enc.encode_tokens(["open the drawer"])
    ref, ref_mask = plain.encode_tokens(["open the drawer."])
    assert feats.shape == (1, 16, 512) and mask.all() and ref_mask.sum() == n
    assert abs(feats[0, :n] - ref[0, :n]).max() < 1e-5  # causal: the sentence's own tokens are the same
    assert enc.spec["tokens"] == "3dda" and enc.encoder_id.endswith(":3dda")
