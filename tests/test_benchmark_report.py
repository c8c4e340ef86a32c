"""benchmarks/report.py: every report names the machine it ran on and is written whole or not at all."""

import importlib
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def report(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("report")


def test_emit_records_the_machine_and_leaves_no_temporary_file(report, tmp_path, capsys):
    out = tmp_path / "sub" / "r.json"
    report.emit({"benchmark": "x", "value": 1}, out)
    saved = json.loads(out.read_text())
    assert saved["value"] == 1
    assert saved["machine"]["logical_cpus"] >= 1 and saved["machine"]["cpu"]
    assert json.loads(capsys.readouterr().out) == saved
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.json"]


def test_emit_keeps_a_machine_the_report_already_names(report, tmp_path):
    out = tmp_path / "r.json"
    report.emit({"machine": {"cpu": "measured elsewhere"}}, out)
    assert json.loads(out.read_text())["machine"] == {"cpu": "measured elsewhere"}
