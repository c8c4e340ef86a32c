"""benchmarks/desk_quality.py: refuses a bad --policies before it trains or evaluates anything."""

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
