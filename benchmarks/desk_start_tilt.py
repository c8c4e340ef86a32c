"""How far off level the hand is when each subtask starts, and how often later subtasks succeed from a tilted
hand, from the chain records of `el3dd evaluate` (each subtask's `start_pose`; older versions did not record it).

Why: the desk expert holds the hand level (roll pi, pitch 0: within 0.005 and 0.012 rad at the 90th percentile
of the demonstrations' frames; the home pose every chain starts from is 0.059 off), so a policy whose hand
tilted during one subtask starts the next from a state its demonstrations never showed. One desk evaluation
recorded a later `open_drawer` (0.18 rad of roll, 0.11 of pitch at its start) that closed on the knob's edge.
This counts it over whole evaluations.

    python benchmarks/desk_start_tilt.py RUN/eval-el3dd-p0.012 OTHER/eval-el3dd-p0.012 --out tilt.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from el3dd_core.evaluation.results import ResultsError, read_evaluation
from report import emit

TILTED = 0.1  # rad: beyond CALVIN's home pose (0.059 off level: roll 3.09, pitch -0.03), where every chain starts


def tilt(pose: list[float]) -> float:
    """The angle (rad) between the hand's approach axis and straight down: 0 for a level hand, whatever its yaw."""
    from el3dd_core.geometry.rotations import euler_to_matrix

    z = euler_to_matrix(np.asarray(pose[3:6], dtype=np.float64))[:, 2]
    return float(np.arccos(np.clip(-z[2], -1.0, 1.0)))


def summarize(records: dict[int, dict]) -> dict:
    first, later = [], []
    for r in records.values():
        for k, sub in enumerate(r["subtasks"]):
            if "start_pose" not in sub:
                continue
            (first if k == 0 else later).append((tilt(sub["start_pose"]), bool(sub["success"])))
    if not first and not later:
        raise ValueError("no subtask has a start_pose (evaluated by an older version?)")

    def stats(rows: list[tuple[float, bool]]) -> dict:
        if not rows:
            return {"subtasks": 0}
        t = np.array([a for a, _ in rows])
        ok = np.array([b for _, b in rows])
        tilted = t > TILTED
        return {"subtasks": len(rows), "tilt_median_rad": round(float(np.median(t)), 4),
                "tilt_p90_rad": round(float(np.quantile(t, 0.9)), 4), "tilted": int(tilted.sum()),
                "success_level": f"{int(ok[~tilted].sum())}/{int((~tilted).sum())}",
                "success_tilted": f"{int(ok[tilted].sum())}/{int(tilted.sum())}"}

    return {"first": stats(first), "later": stats(later)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", type=Path, nargs="+", help="el3dd evaluate output folders.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    report = {"benchmark": "desk_start_tilt", "tilted_above_rad": TILTED, "evaluations": {}}
    for folder in args.evals:
        try:
            _, records = read_evaluation(folder)
        except ResultsError as e:  # it names the file
            raise SystemExit(str(e)) from None
        try:
            report["evaluations"][str(folder)] = summarize(records)
        except ValueError as e:
            raise SystemExit(f"{folder}: {e}") from None
    emit(report, args.out)


if __name__ == "__main__":
    main()
