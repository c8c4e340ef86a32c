"""Would a more compact memory cache buy a desk hour more steps? What a training sample costs, part by part,
and the data time per sample the hour's draws would pay with the cache as it is and with a compact form.

The memory cache (`train-ldm --memory-cache-gb`) keeps each frame finished: float32 images and points at
the policy's size, 0.44 MB for a desk-cpu frame, so a hit is a copy. A compact form would keep what the
frame is made from: the recorded uint8 RGB (only the crop, for a camera that needs no resize first) and
the depth of the pixels the sample keeps; more frames fit, but every hit pays to rebuild the images
(resize) and points (lift) again. The report times each part on the data (one thread, all files open),
simulates the cache filling over the hour's draws (uniform over the index, first come first kept, as the
dataset does) and predicts the data milliseconds per sample of each form.

    python benchmarks/sample_cache.py --data D-h5 --cache-gb 4 --draws 133000 --out sample_cache.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from report import emit

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.dataset import (
    OBSERVATIONS,
    DatasetConfig,
    EpisodeDataset,
    lift_depth,
)
from el3dd_core.encoders.image import prepare_rgb
from el3dd_core.policy.configuration import preset


def hit_rate(frames: np.ndarray, capacity: int, draws: int, seed: int = 0) -> float:
    """Fraction of ``draws`` uniform draws over ``frames`` (the frame id of each index entry) served by a
    cache that keeps the first ``capacity`` distinct frames drawn and never evicts."""
    d = frames[np.random.default_rng(seed).integers(0, len(frames), draws)]
    _, first = np.unique(d, return_index=True)
    kept = np.zeros(int(frames.max()) + 1, bool)
    kept[d[np.sort(first)[:capacity]]] = True
    return float((kept[d].sum() - min(capacity, len(first))) / draws)


def _ms(fn, items) -> float:
    times = []
    for it in items:
        t = time.perf_counter()
        fn(it)
        times.append(time.perf_counter() - t)
    return 1000 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed desk (or CALVIN) dataset.")
    ap.add_argument("--observations", default="mixed", choices=OBSERVATIONS)
    ap.add_argument("--cache-gb", type=float, default=4.0, help="The cache budget (per process under torchrun).")
    ap.add_argument("--draws", type=int, default=133_000, help="Samples one process draws in the hour.")
    ap.add_argument("--samples", type=int, default=400, help="Timed samples (after as many of warm-up).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.cache_gb <= 0 or args.draws < 1 or args.samples < 1:
        raise SystemExit("--cache-gb must be positive, --draws and --samples at least 1")
    torch.set_num_threads(1)
    m = preset("desk-cpu").image_size
    cfg = DatasetConfig(observations=args.observations, model_image_size=m)
    try:
        disk = EpisodeDataset(args.data, cfg)
    except DataError as e:
        raise SystemExit(str(e)) from None
    if len(disk) == 0:
        raise SystemExit(f"{args.data}: no samples")
    ram = EpisodeDataset(args.data, DatasetConfig(observations=args.observations, model_image_size=m, memory_cache_gb=64))
    for fi in range(len(disk.files)):  # open every file once, as a long run has
        disk._file(fi)
    rng = np.random.default_rng(0)
    warm, timed = (rng.integers(0, len(disk), args.samples) for _ in range(2))
    for i in warm:
        disk[int(i)]
    frames = [(disk.index[int(i)][0], disk.index[int(i)][1]) for i in timed]
    size, crop = cfg.resize, cfg.crop

    def read(fs):  # the h5 reads of one frame: both cameras' RGB and depth
        data = disk._datasets[fs[0]]
        return {(k, c): data[f"{k}_{c}"][fs[1]] for c in cfg.cameras for k in ("rgb", "depth")}

    def images(r):  # both cameras' RGB to floats at the policy's size
        return torch.stack([F.interpolate(prepare_rgb(r["rgb", c], size, crop)[None], size=(m, m), mode="bilinear",
                                          align_corners=False)[0] for c in cfg.cameras])

    def points(frame_raw, kept_only: bool):  # both cameras' depth to world points at the policy's size
        (fi, t), r = frame_raw
        small = disk._small[fi]
        for c in cfg.cameras:
            d = torch.from_numpy(r["depth", c].astype(np.float32))[None]
            if kept_only:  # a compact hit lifts only the m x m pixels it kept (a gather, then the lift)
                d = d.reshape(-1)[torch.arange(m * m) % d.numel()].reshape(1, m, m)
            p = lift_depth(d, small[f"K_{c}"][t : t + 1], small[f"T_{c}"][t : t + 1])
            if not kept_only:
                if p.shape[-1] != size:
                    p = F.interpolate(p, size=(size, size), mode="nearest")
                F.interpolate(p[..., crop[0] : crop[1], crop[0] : crop[1]], size=(m, m), mode="nearest")

    raw = [read(fs) for fs in frames]
    parts = {
        "read_ms": _ms(read, frames),
        "images_ms": _ms(images, raw),
        "points_ms": _ms(lambda x: points(x, False), list(zip(frames, raw))),
        "points_kept_pixels_ms": _ms(lambda x: points(x, True), list(zip(frames, raw))),
    }
    miss = _ms(lambda i: disk[int(i)], timed)
    for i in timed:
        ram[int(i)]
    hit = _ms(lambda i: ram[int(i)], timed)
    finished_bytes = ram.memory_cached[1] / max(1, ram.memory_cached[0])
    shapes = {c: (disk._datasets[frames[0][0]][f"rgb_{c}"].shape[1:3]) for c in cfg.cameras}
    compact_bytes = sum((crop[1] - crop[0]) ** 2 * 3 if shapes[c] == (size, size) else shapes[c][0] * shapes[c][1] * 3
                        for c in cfg.cameras) + len(cfg.cameras) * m * m * 4
    ids = {fs: n for n, fs in enumerate(sorted({(fi, s) for fi, s, _ in disk.index}))}
    frame_of = np.array([ids[(fi, s)] for fi, s, _ in disk.index])
    budget = args.cache_gb * 2**30
    forms = {}
    for name, nbytes, hit_ms in (("finished", finished_bytes, hit),
                                 ("compact", compact_bytes, parts["images_ms"] + parts["points_kept_pixels_ms"])):
        cap = int(budget // nbytes)
        rate = hit_rate(frame_of, cap, args.draws)
        forms[name] = {"bytes_per_frame": int(nbytes), "frames_in_budget": cap, "hit_rate": round(rate, 3),
                       "hit_ms": round(hit_ms, 3), "data_ms_per_sample": round(rate * hit_ms + (1 - rate) * miss, 3)}
    emit({"benchmark": "sample_cache", "data": str(args.data), "observations": args.observations,
          "model_image_size": m, "samples_in_index": len(disk), "distinct_frames": len(ids), "cache_gb": args.cache_gb,
          "draws": args.draws, "miss_ms": round(miss, 3), "parts_of_a_miss": {k: round(v, 3) for k, v in parts.items()},
          "forms": forms}, args.out)


if __name__ == "__main__":
    main()
