"""Perfect-plan replay on a preprocessed desk dataset: the ceiling of a policy trained on its targets.

Every segment's keypose intervals are executed as ``PolicyAgent`` executes plans (19 absolute
poses per interval, relative poses added back onto a gripper pose), with targets resampled from
the observed states (3DDA) or from the commanded actions, anchored on the recorded gripper pose
or on the arm's actual pose (``el3dd_core.evaluation.replay``). Reports the fraction of segments
whose task the oracle says was solved, overall and per task.

    python benchmarks/desk_replay.py --data data/desk-h5 --segments 137 --out benchmarks/results/desk_replay.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from el3dd_core.evaluation.envs import DeskEvalEnv
from el3dd_core.evaluation.replay import replay_segment
from report import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed desk dataset.")
    ap.add_argument("--segments", type=int, default=None, help="The first N segments (default: all).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    meta = json.loads((args.data / "meta.json").read_text())
    files = meta["files"][: args.segments]
    env = DeskEvalEnv()
    report = {"benchmark": "desk_replay", "data": str(args.data), "segments": len(files), "results": {}}
    t0 = time.perf_counter()
    try:
        for source in ("states", "actions"):
            for anchor in ("recorded", "actual"):
                per_task: dict[str, list[bool]] = {}
                for f in files:
                    r = replay_segment(env, args.data / f, source, anchor, meta.get("num_poses", 20))
                    per_task.setdefault(r["task"], []).append(r["success"])
                solved = sum(sum(v) for v in per_task.values())
                report["results"][f"{source}/{anchor}"] = {
                    "solved": solved, "fraction": round(solved / max(len(files), 1), 3),
                    "per_task": {t: f"{sum(v)}/{len(v)}" for t, v in sorted(per_task.items())}}
    finally:
        env.close()
    report["seconds"] = round(time.perf_counter() - t0, 1)
    emit(report, args.out)


if __name__ == "__main__":
    main()
