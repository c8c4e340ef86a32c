"""Slow: the same seed gives the same dataset with one or two worker processes (CLI end to end)."""

import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.slow
def test_workers_do_not_change_the_data(tmp_path):
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "collect", "--out", str(out), "--episodes", "2",
                            "--seed", "11", "--chain-length", "1", "--workers", str(workers)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs.append(out)
    a, b = (np.load(o / "ep_start_end_ids.npy") for o in outs)
    np.testing.assert_array_equal(a, b)
    for start, end in a:
        for fid in (start, (start + end) // 2, end):
            za, zb = (np.load(o / f"episode_{fid:07d}.npz") for o in outs)
            for key in ("robot_obs", "scene_obs", "actions", "rgb_static"):
                np.testing.assert_array_equal(za[key], zb[key])
    la, lb = (np.load(o / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item() for o in outs)
    assert la["language"]["ann"] == lb["language"]["ann"] and la["info"]["indx"] == lb["info"]["indx"]
