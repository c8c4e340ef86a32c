"""benchmarks/desk_start_tilt.py: the hand's tilt at each subtask's start, by hand, and the refusals."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("desk_start_tilt")


def test_tilt_is_the_angle_off_straight_down_whatever_the_yaw(bench):
    assert bench.tilt([0, 0, 0, np.pi, 0.0, 1.5]) == pytest.approx(0.0, abs=1e-7)
    assert bench.tilt([0, 0, 0, -np.pi, 0.0, -2.0]) == pytest.approx(0.0, abs=1e-7)
    assert bench.tilt([0, 0, 0, np.pi - 0.2, 0.0, 0.7]) == pytest.approx(0.2, abs=1e-6)
    assert bench.tilt([0, 0, 0, np.pi, 0.3, 0.0]) == pytest.approx(0.3, abs=1e-6)


def test_later_subtasks_from_a_tilted_hand_are_counted_apart(bench, tmp_path):
    level, tilted = [0.1, -0.2, 0.5, 3.09, -0.03, 1.5], [0.1, -0.2, 0.5, np.pi - 0.2, 0.1, 1.5]  # home, then tilted
    rows = [{"index": 0, "success": 2, "subtasks": [{"task": "a", "success": True, "start_pose": level},
                                                  {"task": "b", "success": True, "start_pose": level},
                                                  {"task": "c", "success": False, "start_pose": tilted}]},
            {"index": 1, "success": 0, "subtasks": [{"task": "a", "success": False, "start_pose": level}]}]
    folder = tmp_path / "e"
    folder.mkdir()
    (folder / "eval_config.json").write_text(json.dumps({"chains": 2}))
    (folder / "chains-0-of-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = bench.summarize(bench.read_evaluation(folder)[1])
    assert s["first"]["subtasks"] == 2 and s["first"]["tilted"] == 0 and s["first"]["success_level"] == "1/2"
    assert s["later"]["tilted"] == 1 and s["later"]["success_tilted"] == "0/1" and s["later"]["success_level"] == "1/1"
    old = tmp_path / "old"
    old.mkdir()
    (old / "eval_config.json").write_text(json.dumps({"chains": 1}))
    (old / "chains-0-of-1.jsonl").write_text(json.dumps({"index": 0, "success": 0, "subtasks": [{"task": "a", "success": False}]}) + "\n")
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_start_tilt.py"), str(old)], capture_output=True, text=True)
    assert r.returncode != 0 and "no subtask has a start_pose" in r.stderr and "Traceback" not in r.stderr
