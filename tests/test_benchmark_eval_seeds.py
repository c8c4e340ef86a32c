"""benchmarks/desk_eval_seeds.py: one policy over evaluation seeds, the mean and its interval, the chains
that end alike, and the refusals (another policy or setting, a repeated seed, an unfinished evaluation)."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
CONFIG = {"env": "desk", "chains": 4, "step_budget": 360, "calvin_config": None, "policy": "/runs/p/final_ema",
          "plan_pace": 0.012, "inference_steps": None, "replan_every": None}


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its siblings
    return importlib.import_module("desk_eval_seeds")


def _evaluation(folder: Path, seed: int, lengths: list[int], **config) -> Path:
    """An `el3dd evaluate` folder whose chain i solved its first lengths[i] subtasks."""
    folder.mkdir(parents=True)
    (folder / "eval_config.json").write_text(json.dumps({**CONFIG, "seed": seed, **config}))
    lines = [json.dumps({"index": i, "success": s, "numerics": "abcd1234",
                         "subtasks": [{"task": "open_drawer", "success": k < s, "steps": 50} for k in range(min(s + 1, 5))]})
             for i, s in enumerate(lengths)]
    (folder / "chains-0-of-1.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_mean_spread_and_chains_alike_by_hand(bench, tmp_path):
    a = _evaluation(tmp_path / "a", 0, [2, 0, 1, 3])  # 75 %, 1.5
    b = _evaluation(tmp_path / "b", 1, [2, 1, 0, 1])  # 75 %, 1.0
    c = _evaluation(tmp_path / "c", 2, [2, 1, 1, 0])  # 75 %, 1.0
    s = bench.summarize_eval_seeds([a, b, c])
    assert s["evaluations"] == 3 and s["chains"] == 4 and [r["seed"] for r in s["runs"]] == [0, 1, 2]
    assert s["avg_len"]["mean"] == pytest.approx(3.5 / 3, abs=1e-4)
    sd = (((1.5 - 3.5 / 3) ** 2 + 2 * (1.0 - 3.5 / 3) ** 2) / 2) ** 0.5
    assert s["avg_len"]["sd"] == pytest.approx(sd, abs=1e-4)
    half = 4.303 * sd / 3 ** 0.5
    assert s["avg_len"]["ci95"] == pytest.approx([3.5 / 3 - half, 3.5 / 3 + half], abs=1e-4)
    assert s["success_1"]["sd"] == 0.0 and s["chains_same_length_in_all"] == 1  # only chain 0 ends at 2 in all
    assert s["evaluations_meeting_target"] == 1 and not s["mean_meets_target"]
    assert s["runs"][0]["numerics"] == ["abcd1234"]


def test_refusals_name_the_folder_and_the_problem(bench, tmp_path):
    a = _evaluation(tmp_path / "a", 0, [1, 1, 1, 1])
    with pytest.raises(SystemExit, match="same seed"):
        bench.summarize_eval_seeds([a, _evaluation(tmp_path / "again", 0, [1, 1, 1, 1])])
    with pytest.raises(SystemExit, match=r"b: evaluated with a different plan_pace"):
        bench.summarize_eval_seeds([a, _evaluation(tmp_path / "b", 1, [1, 1, 1, 1], plan_pace=None)])
    with pytest.raises(SystemExit, match=r"c: 1 of 4 chains have no result yet \(first: 3\)"):
        bench.summarize_eval_seeds([a, _evaluation(tmp_path / "c", 1, [1, 1, 1])])
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_eval_seeds.py"), str(a), str(tmp_path / "none")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "none: no eval_config.json" in r.stderr and "Traceback" not in r.stderr
