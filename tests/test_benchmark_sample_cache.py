"""benchmarks/sample_cache.py: the simulated cache's hit rate, and the report on a small desk dataset."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "sample_cache.py"


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPT.parent))  # the script imports its sibling ``report``
    return importlib.import_module("sample_cache")


def test_hit_rate_keeps_the_first_frames_drawn_and_counts_each_frame_once(bench):
    frames = np.arange(1000)
    assert bench.hit_rate(frames, 0, 5000) == 0.0
    # everything fits: every draw but each frame's first is a hit
    d = frames[np.random.default_rng(0).integers(0, 1000, 50_000)]
    assert bench.hit_rate(frames, 1000, 50_000) == pytest.approx(1 - len(np.unique(d)) / 50_000)
    # half the frames fit: about half the draws hit, less the first draws
    assert 0.45 < bench.hit_rate(frames, 500, 200_000) < 0.5
    # an index listing frame 0 as often as the other 99 frames together ("mixed" repeats interval
    # starts): it is among the first 50 frames drawn, so the hits are its half of the draws and 49/99
    # of the other half
    doubled = np.concatenate([np.zeros(99, int), np.arange(1, 100)])
    assert bench.hit_rate(doubled, 50, 100_000) == pytest.approx(0.5 + 0.5 * 49 / 99, abs=0.01)


def test_report_on_a_desk_dataset(desk_h5, tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(desk_h5), "--samples", "8", "--draws", "2000",
                        "--cache-gb", "0.001", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    f, c = rep["forms"]["finished"], rep["forms"]["compact"]
    assert f["bytes_per_frame"] == 2 * 6 * 96 * 96 * 4  # two cameras, float32 RGB and points at 96 px
    assert c["bytes_per_frame"] == 160 * 160 * 3 + 84 * 84 * 3 + 2 * 96 * 96 * 4
    assert c["frames_in_budget"] > f["frames_in_budget"] and 0 <= f["hit_rate"] <= c["hit_rate"] <= 1
    assert rep["miss_ms"] > f["hit_ms"] > 0 and set(rep["parts_of_a_miss"]) == {
        "read_ms", "images_ms", "points_ms", "points_kept_pixels_ms"}


def test_not_a_dataset_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), "--data", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 1 and "not a preprocessed el3dd dataset" in r.stderr and "Traceback" not in r.stderr
