"""benchmarks/desk_quality.py: refuses a bad --policies before it trains or evaluates anything; the train-ldm
commands it runs."""

import os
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


def test_both_policies_train_the_recipe_with_only_budget_seed_and_sets(tmp_path, monkeypatch):
    import argparse

    bench = _bench(monkeypatch)
    args = argparse.Namespace(work=tmp_path, data=tmp_path / "d", steps=None, minutes=None, batch_size=None, train_seed=3,
                              set=["lr=1e-3", "policy.proprio=pose-width"])
    el3dd = bench.train_command(args, "el3dd", ["el3dd"])
    base = bench.train_command(args, "baseline", ["el3dd"])
    for cmd in (el3dd, base):
        assert cmd[cmd.index("--seed") + 1] == "3" and cmd[cmd.index("--preset") + 1] == "desk-cpu"
        assert [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"] == ["lr=1e-3", "policy.proprio=pose-width"]
        options = {a for a in cmd if a.startswith("--")}
        assert options <= {"--out", "--preset", "--seed", "--set", "--vae", "--components"}, options  # the recipe's own
        assert "--resume" not in cmd
    assert el3dd[el3dd.index("--vae") + 1] == str(tmp_path / "vae") and "--vae" not in base
    (tmp_path / "el3dd").mkdir()
    (tmp_path / "el3dd" / "train_config.json").write_text("{}")
    assert bench.train_command(args, "el3dd", ["el3dd"])[-1] == "--resume"
    assert "--resume" not in bench.train_command(args, "baseline", ["el3dd"])
    args.steps, args.minutes = 10, 1.5
    cmd = bench.train_command(args, "baseline", ["el3dd"])
    assert cmd[cmd.index("--steps") + 1] == "10" and cmd[cmd.index("--max-minutes") + 1] == "1.5"


def test_a_bad_set_is_refused_before_anything_trains(tmp_path):
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(work),
                        "--set", "policy.hands=2"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown field 'policy.hands'" in r.stderr and not work.exists()


@pytest.mark.slow
def test_the_benchmark_saves_the_recipe_it_trains(desk_h5, tmp_path):
    """Run end to end on the tiny dataset with budgets only: what the run saved is the desk-cpu recipe's."""
    import json
    from dataclasses import asdict

    from el3dd_core.recipes import recipe

    out = tmp_path / "report.json"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(desk_h5), "--work", str(tmp_path / "w"), "--steps", "2",
                        "--vae-set", "steps=5", "--chains", "1", "--policies", "el3dd", "--bounds", "skip", "--out", str(out)],
                       capture_output=True, text=True, timeout=900, env={**os.environ, "EL3DD_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(out.read_text())
    want = json.loads(json.dumps(asdict(recipe("desk-cpu").train_config())))
    saved = report["runs"]["el3dd"]["training"]
    assert {k for k in want if saved[k] != want[k]} == {"steps", "components", "vae"}
    assert report["recipe"] == "desk-cpu" and report["lr"] == want["lr"] and report["plan_pace"] == "policy"
    assert json.loads((tmp_path / "w" / "eval-el3dd-calvin" / "eval_config.json").read_text())["plan_pace"] == 0.012


def test_processes_train_under_torchrun_and_must_divide_the_batch(tmp_path, monkeypatch):
    bench = _bench(monkeypatch)
    assert bench.launcher(1) == [sys.executable, "-m", "el3dd_cli.main"]
    two = bench.launcher(2)
    assert two[:3] == [sys.executable, "-m", "torch.distributed.run"] and "--nproc_per_node=2" in two
    assert two[-2:] == ["-m", "el3dd_cli.main"]
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(work),
                        "--processes", "3", "--batch-size", "8"], capture_output=True, text=True)  # 3 does not divide 8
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


def test_evaluations_go_to_the_env_asked_for_each_into_its_own_folder(tmp_path, monkeypatch):
    import argparse

    bench = _bench(monkeypatch)
    base = dict(work=tmp_path, chains=100, bound_chains=None, evaluations=2, candidates=1, plan_pace="policy",
                sampler=None, eval_instructions="calvin", bounds="run")
    on_desk = bench.evaluation_commands(argparse.Namespace(env="desk", **base), ["el3dd"], ["el3dd"], "policy")
    on_calvin = bench.evaluation_commands(argparse.Namespace(env="calvin", **base), ["el3dd"], ["el3dd"], "policy")
    assert on_desk[:2] == ("-calvin", "-calvin")  # the folders of the reports before --env
    assert on_calvin[:2] == ("-calvin-on-calvin", "-calvin-on-calvin")
    for (_, _, cmds), env in ((on_desk, "desk"), (on_calvin, "calvin")):
        assert len(cmds) == 4  # two evaluations of the policy, then the expert and random bounds
        assert all(c[c.index("--env") + 1] == env for c in cmds)
        assert [c[2] for c in cmds[2:]] == ["expert", "random"]
        outs = [c[c.index("--out") + 1] for c in cmds]
        assert len(set(outs)) == 4
    assert {Path(c[c.index("--out") + 1]).name for c in on_calvin[2]} == {
        "eval-el3dd-calvin-on-calvin", "eval-el3dd-calvin-on-calvin-seed1", "eval-expert-calvin-on-calvin",
        "eval-random-calvin-on-calvin"}
    skipped = argparse.Namespace(env="desk", **{**base, "bounds": "skip"})
    assert bench.bound_names(skipped) == []
    assert [c[2] for c in bench.evaluation_commands(skipped, ["el3dd"], ["el3dd"], "policy")[2]] == [
        str(tmp_path / "el3dd")] * 2  # --bounds skip: the policy's two evaluations only


def test_env_calvin_without_calvin_env_is_refused_before_any_work(tmp_path):
    pytest.importorskip("el3dd_core")
    try:
        import calvin_env  # noqa: F401
        pytest.skip("calvin_env is installed")
    except ImportError:
        pass
    work = tmp_path / "work"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path / "none"), "--work", str(work), "--env", "calvin"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--env calvin" in r.stderr and "Traceback" not in r.stderr
    assert not work.exists()
