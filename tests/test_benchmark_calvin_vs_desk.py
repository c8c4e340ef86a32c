"""benchmarks/calvin_vs_desk.py: rows recorded as they are measured, in one JSON, resumed on a rerun."""

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "calvin_vs_desk.py"


def _run(*args):
    return subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True, cwd=BENCH.parent)


def test_rows_are_recorded_and_kept_across_runs(tmp_path):
    out = tmp_path / "r.json"
    r = _run("--chains", "2", "--rows", "random", "--envs", "desk", "--work", str(tmp_path / "w"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    (row,) = rep["rows"]
    assert row["label"] == "random" and row["env"] == "desk" and row["chains"] == 2 and row["instructions"] == "calvin"
    assert len(row["intervals"]["success_1"]) == 2 and "| random | desk |" in rep["table"]
    assert rep["protocol"]["instructions"] == "calvin"
    r = _run("--chains", "2", "--rows", "expert", "--envs", "desk", "--work", str(tmp_path / "w"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert [x["label"] for x in json.loads(out.read_text())["rows"]] == ["expert", "random"]  # the earlier row is kept


def test_bad_arguments_are_refused(tmp_path):
    for args, problem in ((["--envs", "gazebo"], "--envs"), (["--rows", "oracle"], "--rows"), (["--policy", "x"], "LABEL=RUN")):
        r = _run("--work", str(tmp_path), *args)
        assert r.returncode != 0 and problem in r.stderr
