"""benchmarks/desk_instruction_gap.py: a policy's plans under training and held-out sentences, on the same states."""

import json
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(desk_h5, policy, out, *extra):
    return subprocess.run([sys.executable, str(BENCHMARKS / "desk_instruction_gap.py"), "--data", str(desk_h5),
                           "--policy", policy, "--threads", "1", "--out", str(out), *extra],
                          capture_output=True, text=True)


def test_same_states_under_both_sentences_per_task(desk_h5, tiny_policy, tmp_path):
    policy = str(tiny_policy / "final")
    done = _run(desk_h5, policy, tmp_path / "gap.json", "--intervals", "2")
    assert done.returncode == 0, done.stderr
    r = json.loads((tmp_path / "gap.json").read_text())
    p = r["policies"][policy]
    assert 0 < r["states"] <= 2 and p["all"]["training"]["n"] == p["all"]["held_out"]["n"] == r["states"]
    assert sum(t["training"]["n"] for t in p["by_task"].values()) == r["states"]
    worst = p["worst_states"]  # sorted by how much the held-out sentence cost, most first
    diffs = [w["held_out_mm"] - w["training_mm"] for w in worst]
    assert diffs == sorted(diffs, reverse=True) and len(worst) == r["states"]
    assert p["all"]["worse_by_20mm"] == sum(d > 20 for d in diffs)
    assert abs(p["all"]["mean_diff_mm"] - sum(diffs) / len(diffs)) < 0.2
    again = _run(desk_h5, policy, tmp_path / "again.json", "--intervals", "2")  # one noise seed per state
    assert json.loads((tmp_path / "again.json").read_text())["policies"][policy]["worst_states"] == worst


def test_not_a_dataset_is_one_line(tmp_path, tiny_policy):
    done = _run(tmp_path, str(tiny_policy / "final"), tmp_path / "x.json")
    assert done.returncode != 0 and "not a preprocessed dataset" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "x.json").exists()
