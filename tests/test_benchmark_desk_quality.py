"""benchmarks/desk_quality.py: refuses a bad --policies before it trains or evaluates anything; the train-ldm
commands it runs."""

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "desk_quality.py"


@pytest.mark.parametrize("policies", ["el3dd,foo", "", "baseline,baseline"])
def test_bad_policies_are_refused_before_any_work(tmp_path, policies):
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(work),
                        "--policies", policies], capture_output=True, text=True)
    assert r.returncode == 2
    assert "--policies" in r.stderr and "el3dd and/or baseline" in r.stderr
    assert not work.exists()


def test_chain_successes_are_listed_by_chain_index(tmp_path, monkeypatch):
    import importlib
    import json

    monkeypatch.syspath_prepend(str(SCRIPT.parent))
    bench = importlib.import_module("desk_quality")
    rows = [{"index": i, "success": s} for i, s in ((2, 0), (0, 3), (1, 1))]
    (tmp_path / "chains-0-of-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.chain_successes(tmp_path) == [3, 1, 0]


def _bench(monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(SCRIPT.parent))
    return importlib.import_module("desk_quality")


def test_train_seed_reaches_both_policies_and_a_started_run_resumes(tmp_path, monkeypatch):
    import argparse

    bench = _bench(monkeypatch)
    args = argparse.Namespace(work=tmp_path, data=tmp_path / "d", steps=10, minutes=1.0, ema=0.9997, lr=3e-4,
                              batch_size=8, memory_cache_gb=0.0, lr_schedule="constant", warmup_steps=0,
                              observations="mixed", instructions="paraphrases", noise_draws=8, compile="eager",
                              instruction_noise=0.4, train_seed=3, backbone=None, value_position=None, fps_update="per-observation",
                              proprio="pose-width", token_stride=4, fps_factor=16,
                              patch_inputs="rgb-xyz", rotation_target="world", augment="rescale")
    el3dd = bench.train_command(args, "el3dd", ["el3dd"])
    base = bench.train_command(args, "baseline", ["el3dd"])
    for cmd in (el3dd, base):
        assert cmd[cmd.index("--seed") + 1] == "3"
        assert cmd[cmd.index("--instruction-noise") + 1] == "0.4"
        assert cmd[cmd.index("--fps-update") + 1] == "per-observation"
        assert cmd[cmd.index("--proprio") + 1] == "pose-width"
        assert cmd[cmd.index("--token-stride") + 1] == "4" and cmd[cmd.index("--fps-factor") + 1] == "16"
        assert cmd[cmd.index("--patch-inputs") + 1] == "rgb-xyz"
        assert cmd[cmd.index("--rotation-target") + 1] == "world"
        assert cmd[cmd.index("--augment") + 1] == "rescale"
        assert "--resume" not in cmd
    assert el3dd[el3dd.index("--vae") + 1] == str(tmp_path / "vae") and "--vae" not in base
    (tmp_path / "el3dd").mkdir()
    (tmp_path / "el3dd" / "train_config.json").write_text("{}")
    assert bench.train_command(args, "el3dd", ["el3dd"])[-1] == "--resume"
    assert "--resume" not in bench.train_command(args, "baseline", ["el3dd"])
    args.token_stride = args.fps_factor = args.patch_inputs = None  # unset: the preset's, so no flag
    assert "--token-stride" not in bench.train_command(args, "el3dd", ["el3dd"])
    assert "--fps-factor" not in bench.train_command(args, "el3dd", ["el3dd"])
    assert "--patch-inputs" not in bench.train_command(args, "el3dd", ["el3dd"])


def test_processes_train_under_torchrun_and_must_divide_the_batch(tmp_path, monkeypatch):
    bench = _bench(monkeypatch)
    assert bench.launcher(1) == [sys.executable, "-m", "el3dd_cli.main"]
    two = bench.launcher(2)
    assert two[:3] == [sys.executable, "-m", "torch.distributed.run"] and "--nproc_per_node=2" in two
    assert two[-2:] == ["-m", "el3dd_cli.main"]
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(work),
                        "--processes", "3", "--batch-size", "8"], capture_output=True, text=True)
    assert r.returncode == 2 and "--processes 3" in r.stderr and not work.exists()


def test_several_evaluations_report_their_means_and_keep_seed_0s_chains(tmp_path, monkeypatch):
    """--evaluations K: seeds 0..K-1 on the same chains; the row's numbers are the means, each evaluation listed."""
    import json

    bench = _bench(monkeypatch)
    assert bench.eval_folder(tmp_path, "el3dd", "-p0.012") == tmp_path / "eval-el3dd-p0.012"
    assert bench.eval_folder(tmp_path, "el3dd", "-p0.012", 2) == tmp_path / "eval-el3dd-p0.012-seed2"
    folders = []
    for seed, lengths in enumerate(([2, 0, 1], [1, 1, 0])):
        f = bench.eval_folder(tmp_path, "el3dd", "", seed)
        f.mkdir()
        (f / "chains-0-of-1.jsonl").write_text("".join(json.dumps({"index": i, "success": s}) + "\n" for i, s in enumerate(lengths)))
        rates = [sum(s >= k for s in lengths) / 3 for k in range(1, 6)]
        (f / "results.json").write_text(json.dumps({"success_rates": rates, "avg_len": sum(lengths) / 3, "chains": 3, "errors": 0}))
        folders.append(f)
    one = bench.policy_row(folders[:1])
    assert one == {"success_rates": [0.667, 0.333, 0.0, 0.0, 0.0], "avg_len": 1.0, "chains": 3, "errors": 0,
                   "chain_successes": [2, 0, 1]}
    two = bench.policy_row(folders)
    assert two["success_rates"] == [round((2 / 3 + 2 / 3) / 2, 3), round((1 / 3 + 0) / 2, 3), 0.0, 0.0, 0.0]
    assert two["avg_len"] == round((1.0 + 2 / 3) / 2, 3) and two["chain_successes"] == [2, 0, 1]
    assert [e["eval_seed"] for e in two["evaluations"]] == [0, 1] and two["evaluations"][1]["chain_successes"] == [1, 1, 0]
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(tmp_path / "w"),
                        "--evaluations", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--evaluations 0" in r.stderr and not (tmp_path / "w").exists()
