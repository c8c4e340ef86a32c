"""Data path speed: preprocess throughput, and training-sample throughput from our h5 episodes versus
reading CALVIN's npz files frame by frame (the reference loaders' pattern). Target: >= 10x.

The npz baseline builds the same sample: it opens the npz of the observed frame (all keys, as
CALVIN's loaders do) and the npz of every frame up to the next keypose for the trajectory.

    python benchmarks/data_throughput.py --out benchmarks/results/data_throughput.json
    python benchmarks/data_throughput.py --src path/to/calvin/split   # on real data
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from el3dd_core.data.calvin_split import FRAME_KEYS, read_segments, resolve_split
from el3dd_core.data.dataset import EpisodeDataset
from el3dd_core.data.preprocess import PreprocessConfig, preprocess
from el3dd_core.geometry.trajectory import keyposes
from report import emit


def npz_samples(split: Path, limit: int) -> list[tuple[int, int]]:
    out = []
    for seg in read_segments(split):
        robot = np.stack([np.load(split / f"episode_{f:07d}.npz")["robot_obs"] for f in range(seg.start, seg.end + 1)])
        k = keyposes(robot[:, :3], robot[:, 14] > 0)
        starts = np.concatenate([[0], k[:-1]])
        out += [(seg.start + int(s), seg.start + int(e)) for s, e in zip(starts, k) if e > s]
    return out[:limit]


def read_npz_sample(split: Path, s: int, e: int) -> None:
    with np.load(split / f"episode_{s:07d}.npz") as z:
        _ = {k: z[k] for k in z.files}
    for f in range(s, e + 1):
        with np.load(split / f"episode_{f:07d}.npz") as z:
            _ = {k: z[k] for k in FRAME_KEYS}  # CALVIN loaders read every observation key of the window


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, default=None, help="CALVIN split; default: collect a small desk dataset")
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="el3dd_data_bench_"))
    try:
        if args.src is None:
            from el3dd_core.data.collect import CollectConfig, collect

            collect(tmp / "split", CollectConfig(episodes=2, seed=0, chain_length=2))
            split = tmp / "split"
        else:
            split = resolve_split(args.src, "training")
        t = time.perf_counter()
        meta = preprocess(split, tmp / "h5", PreprocessConfig())
        pre_secs = time.perf_counter() - t
        ds = EpisodeDataset(tmp / "h5")
        n = min(args.samples, len(ds))
        h5_rates, npz_rates = [], []
        pairs = npz_samples(split, n)
        for _ in range(args.repeats):
            t = time.perf_counter()
            for i in range(n):
                ds[i]
            h5_rates.append(n / (time.perf_counter() - t))
            t = time.perf_counter()
            for s, e in pairs:
                read_npz_sample(split, s, e)
            npz_rates.append(len(pairs) / (time.perf_counter() - t))
        h5, npz = float(np.median(h5_rates)), float(np.median(npz_rates))
        emit({"benchmark": "data_throughput", "source": "desk collect" if args.src is None else str(args.src),
              "preprocess_frames_per_s": round(meta["frames"] / pre_secs, 1), "frames": meta["frames"],
              "h5_samples_per_s": round(h5, 1), "npz_samples_per_s": round(npz, 1), "speedup": round(h5 / npz, 1),
              "note": "h5 samples include lifting depth to points and resampling targets; npz only reads files",
              "samples": n, "repeats": args.repeats}, args.out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
