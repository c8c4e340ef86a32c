"""Perfect-plan replay on a preprocessed desk dataset: the ceiling of a policy trained on its targets.

Every segment's keypose intervals are executed as ``PolicyAgent`` executes plans (19 absolute
poses per interval, relative poses added back onto a gripper pose), with targets resampled from
the observed states (3DDA) or from the commanded actions, anchored on the recorded gripper pose
or on the arm's actual pose (``el3dd_core.evaluation.replay``). Reports the fraction of segments
whose task the oracle says was solved, overall and per task.

``--shortfalls`` replays every plan that many millimetres short of its keypose (``replay_segment``'s
``shortfall``): how much a dataset's demonstrations forgive a policy that stops short. ``--episodes N``
keeps the segments of collect's first N episodes, so two datasets collected with the same seed (and
another ``--segment-end``) are compared on the same chains.

    python benchmarks/desk_replay.py --data data/desk-h5 --segments 137 --out benchmarks/results/desk_replay.json
    python benchmarks/desk_replay.py --data D60-h5 DM-h5 --episodes 60 --sources actions --anchors recorded \\
        --shortfalls 0,5,10,20 --out desk_replay_shortfall.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from el3dd_core.evaluation.envs import DeskEvalEnv
from el3dd_core.evaluation.replay import replay_segment
from report import emit


def _csv(text: str, allowed: tuple | None, what: str, ap) -> list:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items or (allowed and any(t not in allowed for t in items)):
        ap.error(f"{what}: a comma list of {', '.join(allowed) if allowed else 'numbers'}, got {text!r}")
    return items


def _episode(path: Path, frames_per_episode: int) -> int:
    """The collect episode a segment comes from: collect gives episode e the frames from e * frames_per_episode."""
    import h5py

    with h5py.File(path, "r") as h:
        return int(h.attrs["start_frame"]) // frames_per_episode


def replay_dataset(env, data: Path, files: list[str], sources, anchors, shortfalls_mm, num_poses: int) -> dict:
    results = {}
    for source in sources:
        for anchor in anchors:
            for mm in shortfalls_mm:
                per_task: dict[str, list[bool]] = {}
                for f in files:
                    r = replay_segment(env, data / f, source, anchor, num_poses, shortfall=mm / 1000)
                    per_task.setdefault(r["task"], []).append(r["success"])
                solved = sum(sum(v) for v in per_task.values())
                key = f"{source}/{anchor}" + (f"/short{mm:g}mm" if len(shortfalls_mm) > 1 or mm else "")
                results[key] = {"solved": solved, "fraction": round(solved / max(len(files), 1), 3),
                                "per_task": {t: f"{sum(v)}/{len(v)}" for t, v in sorted(per_task.items())}}
    return results


def main() -> None:
    from el3dd_core.data.collect import FRAMES_PER_EPISODE
    from el3dd_core.evaluation.replay import ANCHORS
    from el3dd_core.geometry.trajectory import TARGET_SOURCES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="Preprocessed desk dataset(s).")
    ap.add_argument("--segments", type=int, default=None, help="The first N segments (default: all).")
    ap.add_argument("--episodes", type=int, default=None,
                    help="Only the segments of collect's episodes 0..N-1 (by their start frame).")
    ap.add_argument("--sources", default=",".join(TARGET_SOURCES), help="Comma list of target sources.")
    ap.add_argument("--anchors", default=",".join(ANCHORS), help="Comma list of anchors.")
    ap.add_argument("--shortfalls", default="0", help="Comma list of millimetres every plan stops short.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    sources = _csv(args.sources, TARGET_SOURCES, "--sources", ap)
    anchors = _csv(args.anchors, ANCHORS, "--anchors", ap)
    try:
        shortfalls = [float(v) for v in _csv(args.shortfalls, None, "--shortfalls", ap)]
    except ValueError:
        ap.error(f"--shortfalls: a comma list of millimetres, got {args.shortfalls!r}")
    if any(v < 0 for v in shortfalls):
        ap.error(f"--shortfalls must be >= 0, got {args.shortfalls!r}")
    env = DeskEvalEnv()
    report = {"benchmark": "desk_replay", "datasets": {}}
    t0 = time.perf_counter()
    try:
        for data in args.data:
            meta_path = data / "meta.json"
            if not meta_path.exists():
                raise SystemExit(f"error: {data}: not a preprocessed dataset (no meta.json)")
            meta = json.loads(meta_path.read_text())
            files = meta["files"]
            if args.episodes is not None:
                files = [f for f in files if _episode(data / f, FRAMES_PER_EPISODE) < args.episodes]
            files = files[: args.segments]
            report["datasets"][str(data)] = {
                "segments": len(files),
                "results": replay_dataset(env, data, files, sources, anchors, shortfalls, meta.get("num_poses", 20))}
    finally:
        env.close()
    if len(args.data) == 1:  # the single-dataset layout of earlier reports
        (name, only), = report["datasets"].items()
        report = {"benchmark": "desk_replay", "data": name, **only}
    report["seconds"] = round(time.perf_counter() - t0, 1)
    emit(report, args.out)


if __name__ == "__main__":
    main()
