"""Results state their protocol and 95 % intervals of avg len (bootstrap) and success@1 (Wilson)."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from el3dd_cli.main import app
from el3dd_core.evaluation.results import (
    bootstrap_interval,
    intervals,
    merge,
    read_chains,
    summarize,
    wilson_interval,
)
from el3dd_core.evaluation.runner import EvalConfig, evaluate


@pytest.fixture(autouse=True)
def _chain_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path_factory.getbasetemp() / "el3dd-cache"))


def _chains(lengths):
    return [{"success": int(l), "subtasks": [{"task": "open_drawer", "success": l > 0}]} for l in lengths]


def test_success_1_interval_is_wilsons_score_interval():
    lengths = [0, 1, 3, 0, 5, 2, 0, 0, 4, 1]  # 6 of 10 chains solved their first subtask
    z = 1.959963984540054
    n, p = 10, 0.6
    centre = (p + z ** 2 / (2 * n)) / (1 + z ** 2 / n)
    half = z / (1 + z ** 2 / n) * math.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2))
    s = summarize(_chains(lengths), {})
    lo, hi = s["intervals"]["success_1"]
    assert (lo, hi) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert (lo, hi) == pytest.approx((0.3127, 0.8318), abs=1e-4)  # the textbook value for 6 of 10
    assert wilson_interval(0, 10)[0] == 0.0 and 0 < wilson_interval(0, 10)[1] < 0.3  # not Wald's [0, 0]
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(10, 10)[0] > 0.7
    assert wilson_interval(0, 0) is None and summarize([], {})["intervals"]["success_1"] is None


def test_avg_len_interval_is_a_fixed_seed_bootstrap_that_narrows_with_chains():
    lengths = [0, 1, 3, 0, 5, 2, 0, 0, 4, 1]
    mean = np.mean(lengths)
    lo, hi = bootstrap_interval(lengths)
    assert lo < mean < hi and 0 <= lo and hi <= 5
    assert bootstrap_interval(lengths) == [lo, hi]  # default_rng(0): recomputing gives the same interval
    assert bootstrap_interval(list(reversed(lengths))) == [lo, hi]  # nor does the chains' order matter
    lo10, hi10 = bootstrap_interval(lengths * 10)
    assert lo10 < mean < hi10 and hi10 - lo10 < 0.5 * (hi - lo)  # 10x the chains: about 1/sqrt(10) as wide
    assert bootstrap_interval([2, 2, 2]) == [2.0, 2.0] and bootstrap_interval([]) is None
    iv = intervals(_chains(lengths))
    assert iv["avg_len"] == [lo, hi] and iv["level"] == 0.95
    assert "Wilson" in iv["method"] and "bootstrap" in iv["method"] and "default_rng(0)" in iv["method"]


def test_results_json_holds_the_protocol_and_intervals_and_merges_recompute_them(tmp_path):
    base = dict(policy="random", chains=4, step_budget=2, seed=3)
    s = evaluate(EvalConfig(**base, instructions="desk"), tmp_path / "whole")
    results = json.loads((tmp_path / "whole" / "results.json").read_text())
    assert results["protocol"] == {"env": "desk", "chains": 4, "protocol_chains": 4, "step_budget": 2,
                                   "instructions": "desk", "seed": 3}
    assert set(results["intervals"]) == {"avg_len", "success_1", "level", "method"}
    assert results["intervals"]["avg_len"][0] <= s["avg_len"] <= results["intervals"]["avg_len"][1]
    assert results["intervals"]["success_1"][0] <= s["success_rates"][0] <= results["intervals"]["success_1"][1]

    for i in (0, 1):
        evaluate(EvalConfig(**base, shard=(i, 2)), tmp_path / f"s{i}")
    shard = json.loads((tmp_path / "s1" / "results-1-of-2.json").read_text())
    assert shard["protocol"]["chains"] == 2 and shard["protocol"]["protocol_chains"] == 4
    assert shard["protocol"]["shard"] == [1, 2]
    # give the chains lengths that tell intervals of a shard from intervals of all four
    for i, made_up in ((0, [5, 3]), (1, [0, 1])):
        log = tmp_path / f"s{i}" / f"chains-{i}-of-2.jsonl"
        records = read_chains(log)
        log.write_text("".join(json.dumps({**r, "success": l}) + "\n" for r, l in zip(records, made_up)))
    merged = merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    assert merged["protocol"] == {"env": "desk", "chains": 4, "protocol_chains": 4, "step_budget": 2,
                                  "instructions": "calvin", "seed": 3}
    assert merged["avg_len"] == 2.25
    assert merged["intervals"]["avg_len"] == bootstrap_interval([5, 0, 3, 1])
    assert merged["intervals"]["success_1"] == wilson_interval(3, 4)
    assert json.loads((tmp_path / "m" / "results.json").read_text())["intervals"] == merged["intervals"]


def test_cli_prints_the_protocol_and_intervals_under_the_table(tmp_path):
    r = CliRunner()
    res = r.invoke(app, ["evaluate", "zero", "--chains", "2", "--step-budget", "3", "--seed", "5",
                         "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    assert ("protocol: --env desk, CALVIN's first 2 chains, 3 steps per subtask, --instructions calvin "
            "(CALVIN's validation sentences), --seed 5") in res.output
    assert "95 % intervals over chains: avg len 0.00 [0.00, 0.00] (bootstrap), success@1 0.0% [0.0%, 65.8%] (Wilson)" \
        in res.output
    for i in range(2):
        res = r.invoke(app, ["evaluate", "zero", "--chains", "2", "--step-budget", "3", "--shard", f"{i}/2",
                             "--out", str(tmp_path / f"s{i}")])
        assert res.exit_code == 0, res.output
    assert "1 of CALVIN's first 2 chains (shard 1/2)" in res.output
    res = r.invoke(app, ["merge-eval", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")])
    assert res.exit_code == 0, res.output
    assert "protocol: --env desk, CALVIN's first 2 chains, 3 steps per subtask" in res.output
    assert "success@1 0.0% [0.0%, 65.8%] (Wilson)" in res.output


def _fake_run(root, ema: bool):
    import json as _json

    for name in ("final", "final_ema"):
        (root / name).mkdir(parents=True)
        (root / name / "processor.json").write_text("{}")
        (root / name / "model.safetensors").write_bytes(b"")
    (root / "train_config.json").write_text(_json.dumps({"train": {"ema_decay": 0.999 if ema else 0.0}}))
    return root


def test_an_evaluation_pins_the_weights_it_evaluates_and_an_old_run_pin_meant_final(tmp_path):
    """``evaluate RUN`` evaluates the EMA weights of a run trained with EMA and pins that folder; a folder
    evaluated by an older version pinned the run itself, which meant ``final``: resuming it with the EMA
    weights is refused, with those of a run without EMA it goes on."""
    import json as _json

    from el3dd_core.evaluation.results import ResultsError, check_config
    from el3dd_core.evaluation.runner import EvalConfig

    for ema, want in ((True, "final_ema"), (False, "final")):
        run = _fake_run(tmp_path / f"run{int(ema)}", ema)
        pinned = EvalConfig(policy=str(run), chains=2).pinned()
        assert pinned["policy"] == str((run / want).resolve())
        out = tmp_path / f"eval{int(ema)}"
        out.mkdir()
        old = dict(pinned, policy=str(run.resolve()))
        (out / "eval_config.json").write_text(_json.dumps(old))
        if ema:
            with pytest.raises(ResultsError, match="different policy"):
                check_config(out, pinned)
        else:
            check_config(out, pinned)
