"""Desk speed: physics step rate without rendering, render cost per camera, collect throughput.

Medians over several repeats (this machine is noisy). Targets: >= 500 physics steps/s on one core.

    python benchmarks/desk_speed.py --out benchmarks/results/desk_speed.json
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from el3dd_core.sim.desk_env import DeskEnv
from report import emit


def _median_rate(fn, n: int, repeats: int) -> tuple[float, list[float]]:
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(n / (time.perf_counter() - t))
    return float(np.median(rates)), [round(r, 1) for r in rates]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--collect-episodes", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    env = DeskEnv(render=())
    env.reset()
    rng = np.random.default_rng(0)
    actions = [np.concatenate([rng.uniform(-0.5, 0.5, 6), [1.0]]) for _ in range(64)]
    k = iter(range(10**9))

    def physics_step():
        i = next(k)
        if i % 200 == 0:
            env.reset()
        env.step(actions[i % 64], render=())

    steps_per_s, step_runs = _median_rate(physics_step, 300, args.repeats)
    render = {}
    for cam in ("static", "gripper"):
        rate, _ = _median_rate(lambda: env.get_obs((cam,)), 20, args.repeats)
        render[cam] = {"ms_per_frame": round(1000 / rate, 2)}
    both, _ = _median_rate(lambda: env.step(actions[0], render=("static", "gripper")), 20, args.repeats)
    env.close()

    from el3dd_core.data.collect import CollectConfig, collect

    tmp = Path(tempfile.mkdtemp(prefix="el3dd_bench_"))
    try:
        t = time.perf_counter()
        summary = collect(tmp / "d", CollectConfig(episodes=args.collect_episodes, seed=0, chain_length=2))
        secs = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = {
        "benchmark": "desk_speed", "cpu_count": os.cpu_count(), "repeats": args.repeats,
        "physics_steps_per_s_no_render": round(steps_per_s, 1), "physics_runs": step_runs,
        "render_ms": render, "step_with_both_cameras_per_s": round(both, 1),
        "collect": {"episodes": summary["episodes"], "frames": summary["frames"], "seconds": round(secs, 1),
                    "frames_per_s_both_cameras": round(summary["frames"] / secs, 1), "workers": 1},
    }
    emit(report, args.out)


if __name__ == "__main__":
    main()
