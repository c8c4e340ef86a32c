"""Optional frozen-feature cache: a frozen backbone's features of every training sample's cameras.

With the cache, a training step reads features instead of running the frozen trunk (for 3DDA's
RN50 that is 120 ms per sample pair on 2 CPU cores). The trade-off: cached features belong to the
un-augmented images, so the cache cannot be combined with image augmentation (the dataset
refuses the combination), and it takes disk space (RN50 res3..res5 in fp16: ~0.7 MB per camera
per sample). Only the frames that are observed by a sample (segment start and keyposes) are cached.

Layout: ``DST/features/<backbone_id>/<episode name>.h5`` with ``frames`` (N,) and
``<camera>/<level>`` (N, C, h, w) float16; attributes record backbone, resize and crop.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import torch

from el3dd_core.data.calvin_split import DataError
from el3dd_core.encoders.image import prepare_rgb
from el3dd_core.geometry.trajectory import sample_intervals
from el3dd_core.io import atomic_path

CACHE_LEVELS = ("res3", "res4", "res5")  # the stride-8 FPN level needs its top-down inputs


def cache_path(dst: Path, backbone_id: str, episode: str) -> Path:
    return Path(dst) / "features" / backbone_id / (Path(episode).stem + ".h5")


def write_feature_cache(dst: str | Path, backbone, cameras=("static", "gripper"), resize: int = 200,
                        crop: tuple[int, int] = (20, 180), levels=CACHE_LEVELS, batch: int = 8,
                        on_file: Callable[[str], None] | None = None) -> int:
    """Cache features for every episode in ``dst/meta.json``; files already cached are kept."""
    dst = Path(dst)
    meta_path = dst / "meta.json"
    if not meta_path.exists():
        raise DataError(f"{dst}: not a preprocessed el3dd dataset (no meta.json)")
    files = json.loads(meta_path.read_text())["files"]
    written = 0
    for name in files:
        out = cache_path(dst, backbone.backbone_id, name)
        if not out.exists():
            with h5py.File(dst / name, "r") as h:
                frames = np.array(sorted({s for s, _ in sample_intervals(h["keyposes"][:])}), dtype=np.int64)
                feats = {}
                for cam in cameras:
                    imgs = torch.stack([prepare_rgb(h[f"rgb_{cam}"][int(t)], resize, crop) for t in frames])
                    chunks = [backbone(imgs[i : i + batch], levels) for i in range(0, len(imgs), batch)]
                    for lv in levels:
                        feats[f"{cam}/{lv}"] = torch.cat([c[lv] for c in chunks]).half().numpy()
            with atomic_path(out, ".h5") as tmp:
                with h5py.File(tmp, "w") as f:
                    f.attrs.update({"backbone_id": backbone.backbone_id, "resize": resize, "crop": list(crop),
                                    "cameras": list(cameras), "levels": list(levels)})
                    f.create_dataset("frames", data=frames)
                    for k, v in feats.items():
                        f.create_dataset(k, data=v)
            written += 1
        if on_file:
            on_file(name)
    return written
