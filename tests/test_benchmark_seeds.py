"""benchmarks/desk_seeds.py: one recipe over training seeds, the mean and its interval, and the refusals (another
recipe, a repeated seed, not a report)."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
RECIPE = {"benchmark": "desk_quality", "lr": 6e-4, "batch_size": 16, "chains": 100, "steps": None}


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its sibling ``report``
    return importlib.import_module("desk_seeds")


def _report(path: Path, seed: int, rates: list[float], **settings) -> Path:
    avg_len = sum(rates)
    path.write_text(json.dumps({**RECIPE, "train_seed": seed, "data_frames": 57000 + seed, "seconds": {"train": 3600 + seed},
                                **settings, "policies": {"el3dd": {"success_rates": rates, "avg_len": avg_len,
                                                                   "chains": 100, "train_steps": 13000 + seed}}}))
    return path


def test_mean_spread_and_interval_by_hand(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0]),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1]),
             _report(tmp_path / "c.json", 2, [0.8, 0.5, 0.3, 0.2, 0.1])]
    s = bench.summarize_seeds(paths)
    assert s["seeds"] == 3
    assert s["success_1"]["mean"] == pytest.approx(0.7)
    assert s["success_1"]["sd"] == pytest.approx(0.1)
    half = 4.303 * 0.1 / 3 ** 0.5  # Student's t, 2 degrees of freedom
    assert s["success_1"]["ci95"] == pytest.approx([0.7 - half, 0.7 + half], abs=1e-4)
    assert s["avg_len"]["mean"] == pytest.approx((1.3 + 1.7 + 1.9) / 3, abs=1e-4)
    assert s["mean_success_rates"][1] == pytest.approx((0.4 + 0.5 + 0.5) / 3, abs=1e-4)
    assert [r["met"] for r in s["runs"]] == [False, True, True]
    assert s["seeds_meeting_target"] == 2
    assert s["mean_meets_target"] is True  # 70 % and 1.63
    assert [r["train_steps"] for r in s["runs"]] == [13000, 13001, 13002]


def test_mean_below_the_target_is_said(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.76, 0.43, 0.26, 0.13, 0.04]),
             _report(tmp_path / "b.json", 1, [0.62, 0.36, 0.16, 0.07, 0.02])]
    s = bench.summarize_seeds(paths)
    assert s["seeds_meeting_target"] == 1 and s["mean_meets_target"] is False
    assert s["avg_len"]["mean"] == pytest.approx((1.62 + 1.23) / 2)


def test_one_seed_has_no_spread(bench, tmp_path):
    s = bench.summarize_seeds([_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])])
    assert s["avg_len"]["sd"] is None and s["avg_len"]["ci95"] is None


def test_the_t_quantile_between_tabulated_degrees_is_the_wider(bench):
    assert bench.t975(11) == bench.T975[10]
    assert bench.t975(100) == bench.T975[30]


def test_settings_only_older_reports_lack_are_listed_not_refused(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], fps_update="per-observation"),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1])]
    assert bench.summarize_seeds(paths)["settings_not_in_every_report"] == ["fps_update"]


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCHMARKS / "desk_seeds.py"), *map(str, args)], capture_output=True, text=True)


def test_another_recipe_is_refused_naming_the_setting(tmp_path):
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], lr=1.2e-3)
    r = _run(a, b)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "lr differs" in r.stderr and "b.json: 0.0012" in r.stderr


def test_a_repeated_seed_and_a_bad_file_are_refused(tmp_path):
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])
    b = _report(tmp_path / "b.json", 0, [0.7, 0.5, 0.3, 0.1, 0.1])
    r = _run(a, b)
    assert r.returncode != 0 and "same training seed" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    r = _run(a, bad)
    assert r.returncode != 0 and "bad.json: not a desk_quality report" in r.stderr and "Traceback" not in r.stderr


def test_the_report_is_written(tmp_path):
    out = tmp_path / "seeds.json"
    r = _run(_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0]),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1]), "--out", out)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["benchmark"] == "desk_seeds" and report["seeds"] == 2 and "machine" in report


def test_reports_averaging_more_evaluations_are_the_same_recipe(bench, tmp_path):
    """desk_quality.py --evaluations measures an hour more precisely; it does not change the recipe."""
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], evaluations=1)
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], evaluations=3)
    b_report = json.loads(b.read_text())
    b_report["policies"]["el3dd"]["evaluations"] = [{"eval_seed": s} for s in range(3)]
    b.write_text(json.dumps(b_report))
    s = bench.summarize_seeds([a, b])
    assert [r["evaluations"] for r in s["runs"]] == [1, 3] and s["seeds"] == 2


def test_settings_named_may_differ_are_listed_per_report_and_others_still_refused(tmp_path):
    """Hours stopped at step counts matched to another frame's hours: one recipe but for where they stopped."""
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], steps=13000)
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], steps=18123)
    r = _run(a, b)
    assert r.returncode != 0 and "steps differs" in r.stderr
    out = tmp_path / "seeds.json"
    r = _run(a, b, "--may-differ", "steps", "--out", out)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["settings_allowed_to_differ"] == {"steps": [13000, 18123]}
    c = _report(tmp_path / "c.json", 2, [0.7, 0.5, 0.3, 0.1, 0.1], steps=18123, lr=1.2e-3)
    r = _run(a, c, "--may-differ", "steps")
    assert r.returncode != 0 and "lr differs" in r.stderr
