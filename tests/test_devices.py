"""Where el3dd computes (``--device``): the resolver, and the CPU results the device plumbing must keep.

The tests marked ``gpu`` run only where torch sees a CUDA GPU; on a CPU machine they skip.
"""

import pytest
import torch
from typer.testing import CliRunner

from el3dd_cli.main import app
from el3dd_core import devices
from el3dd_core.devices import check_device_name, resolve_device, seeded_randn, to_device
from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.training.train_policy import TrainConfig, train

from conftest import TINY_POLICY

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("name", ["auto", "cpu", "cuda", "cuda:0", "cuda:12"])
def test_device_names_accepted(name):
    check_device_name(name)


@pytest.mark.parametrize("name", ["gpu", "CUDA", "cuda:", "cuda:x", "mps", ""])
def test_device_names_refused(name):
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N"):
        check_device_name(name)
    with pytest.raises(ValueError, match="device must be"):
        TrainConfig(device=name)


def test_auto_is_the_cpu_without_a_gpu_and_cuda_is_an_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") == resolve_device("cpu")
    for name in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match="sees no CUDA GPU"):
            resolve_device(name)


def test_under_torchrun_auto_and_cuda_are_the_local_rank_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_device("auto") == torch.device("cuda", 1) == resolve_device("cuda")
    assert resolve_device("cuda:0") == torch.device("cuda", 0)  # explicit: as given
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setenv("LOCAL_RANK", "2")
    with pytest.raises(ValueError, match="GPU 2 asked for, 2 visible"):
        resolve_device("auto")
    monkeypatch.delenv("LOCAL_RANK")
    assert resolve_device("auto") == torch.device("cuda", 0)


def test_to_device_on_the_cpu_keeps_the_tensors_themselves():
    batch = {"a": torch.zeros(2), "b": (torch.ones(1), None), "c": [torch.arange(3)], "n": 3}
    moved = to_device(batch, torch.device("cpu"))
    assert moved["a"] is batch["a"] and moved["b"][0] is batch["b"][0] and moved["c"][0] is batch["c"][0]
    assert moved["b"][1] is None and moved["n"] == 3 and isinstance(moved["b"], tuple)


def test_seeded_randn_on_the_cpu_is_torch_randn():
    like = torch.zeros(1, dtype=torch.float64)
    a = seeded_randn((3, 4), torch.Generator().manual_seed(5), like)
    b = torch.randn((3, 4), generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    assert torch.equal(a, b) and a.dtype == torch.float64


def test_training_reports_its_device(desk_h5, tmp_path):
    out = train(desk_h5, tmp_path / "r", TrainConfig(steps=1, batch_size=2, val_every=0, checkpoint_every=0, device="cpu"),
                policy_config=PolicyConfig(**TINY_POLICY))
    assert out["device"] == "cpu"


@no_gpu
def test_train_ldm_on_a_missing_gpu_is_one_line_and_writes_nothing(desk_h5, tmp_path):
    res = CliRunner().invoke(app, ["train-ldm", str(desk_h5), "--out", str(tmp_path / "r"), "--steps", "1", "--device", "cuda"])
    assert res.exit_code == 1, res.output
    assert "sees no CUDA GPU" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()
    res = CliRunner().invoke(app, ["train-ldm", str(desk_h5), "--out", str(tmp_path / "r"), "--steps", "1", "--device", "tpu"])
    assert res.exit_code == 1 and "device must be" in res.output


@no_gpu
def test_evaluate_on_a_missing_gpu_is_one_line(tiny_policy, tmp_path):
    res = CliRunner().invoke(app, ["evaluate", str(tiny_policy), "--chains", "1", "--device", "cuda", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1, res.output
    assert "--device" in res.output and "sees no CUDA GPU" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


def test_a_cpu_evaluation_pins_no_device(monkeypatch):
    """Folders evaluated before --device existed resume; a GPU evaluation is pinned to the GPU."""
    from el3dd_core.evaluation.runner import EvalConfig

    assert "device" not in EvalConfig(policy="some/policy", device="cpu").pinned()
    monkeypatch.setattr(devices.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(devices.torch.cuda, "device_count", lambda: 1)
    assert EvalConfig(policy="some/policy", device="auto").pinned()["device"] == "cuda"
    assert "device" not in EvalConfig(policy="zero", device="auto").pinned()  # a reference agent computes nothing there
    monkeypatch.setattr(devices.torch.cuda, "is_available", lambda: False)
    assert "device" not in EvalConfig(policy="zero", device="cuda").pinned()


# ----------------------------------------------------------------------------- on a GPU
@gpu
def test_gpu_training_draws_the_cpu_run_s_batches_and_noise(desk_h5, tmp_path):
    """Same seed, same samples and noises: the losses agree to rounding, the checkpoints load anywhere."""
    logs = {}
    for dev in ("cpu", "cuda"):
        logs[dev] = []
        train(desk_h5, tmp_path / dev, TrainConfig(steps=3, batch_size=4, val_every=3, val_fraction=0.5, val_samples=2,
                                                   checkpoint_every=2, ema_decay=0.9, device=dev),
              on_step=lambda s, log, d=dev: logs[d].append(log), policy_config=PolicyConfig(**TINY_POLICY))
    for a, b in zip(logs["cpu"], logs["cuda"]):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-3, abs=1e-4)
    out = train(desk_h5, tmp_path / "cuda", TrainConfig(steps=4, batch_size=4, val_every=0, val_fraction=0.5,
                                                          checkpoint_every=2, ema_decay=0.9, device="cuda"),
                resume=True, policy_config=PolicyConfig(**TINY_POLICY))
    assert out["step"] == 4 and out["device"].startswith("cuda")


@gpu
def test_gpu_policy_plans_as_the_cpu_policy(tiny_policy):
    from el3dd_core.evaluation.envs import DeskEvalEnv
    from el3dd_core.policy.inference import Policy
    from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs

    env = DeskEvalEnv()
    env.reset(*state_to_scene_obs(evaluation_chains(1)[0][0], env.spots))
    obs = env.observe(("static", "gripper"))
    env.close()
    plans = {d: Policy.from_pretrained(tiny_policy / "final", device=d).predict(obs, "open the drawer",
                                                                                 torch.Generator().manual_seed(0))
             for d in ("cpu", "cuda")}
    for k in ("xyz", "euler"):
        assert abs(plans["cpu"][k] - plans["cuda"][k]).max() < 1e-3, k


def _vae_run(desk_h5, out, device):
    from el3dd_core.training.train_vae import VAETrainConfig, train_vae
    from el3dd_core.vae.configuration import VAEConfig

    logs = []
    res = train_vae(desk_h5, out, VAETrainConfig(steps=3, batch_size=8, val_every=3, checkpoint_every=0, device=device),
                    VAEConfig(width=32, num_layers=1), on_step=lambda s, log: logs.append(log))
    return res, logs


def test_train_vae_reports_its_device(desk_h5, tmp_path):
    res, _ = _vae_run(desk_h5, tmp_path / "v", "cpu")
    assert res["device"] == "cpu"


@no_gpu
def test_train_vae_on_a_missing_gpu_is_one_line_and_writes_nothing(desk_h5, tmp_path):
    res = CliRunner().invoke(app, ["train-vae", str(desk_h5), "--out", str(tmp_path / "v"), "--steps", "1", "--device", "cuda:0"])
    assert res.exit_code == 1 and "sees no CUDA GPU" in res.output and "Traceback" not in res.output, res.output
    assert not (tmp_path / "v").exists()


@gpu
def test_gpu_vae_trains_as_on_the_cpu(desk_h5, tmp_path):
    (a, la), (b, lb) = _vae_run(desk_h5, tmp_path / "c", "cpu"), _vae_run(desk_h5, tmp_path / "g", "cuda")
    for x, y in zip(la, lb):
        assert y["loss"] == pytest.approx(x["loss"], rel=1e-3, abs=1e-5)
    assert b["scale_factor"] == pytest.approx(a["scale_factor"], rel=1e-3)
