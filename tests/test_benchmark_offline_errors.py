"""benchmarks/desk_offline_errors.py: a policy's planned span beside its error, overall and per task."""

import json
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_spans_and_errors_per_task(desk_h5, tiny_policy, tmp_path):
    out = tmp_path / "offline.json"
    policy = str(tiny_policy / "final")
    subprocess.run([sys.executable, str(BENCHMARKS / "desk_offline_errors.py"), "--data", str(desk_h5), "--policy", policy,
                    "--samples", "8", "--mlp-train-samples", "8", "--mlp-samples", "64", "--threads", "1", "--out", str(out)],
                   check=True, capture_output=True, text=True)
    r = json.loads(out.read_text())
    for split in ("train", "held_out"):
        rows, tasks = r["splits"][split], r["by_task"][split]
        assert rows[policy + ":span"]["all"]["n"] == rows["stay_still"]["all"]["n"] == sum(t["n"] for t in tasks.values())
        for t in tasks.values():  # every task has the reference, the error and the span, in mm
            assert {"stay_still", policy, policy + ":span"} <= set(t) and all(t[k] >= 0 for k in t)
        # the span is a distance from the gripper: by the triangle inequality |error - keypose distance| <= span
        assert all(abs(t[policy] - t["stay_still"]) <= t[policy + ":span"] + 0.1 for t in tasks.values() if t["n"] == 1)
