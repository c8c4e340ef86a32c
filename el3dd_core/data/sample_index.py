"""Which frame each training sample observes and which keypose its trajectory runs to.

Only this index is held for a whole dataset (a few ints per sample); frames are read on demand.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from el3dd_core.geometry.trajectory import sample_intervals

OBSERVATIONS = ("keyposes", "frames", "mixed")


@dataclass(frozen=True)
class SampleIndex:
    """samples: (file id, observed frame, next keypose) of every sample, in sample order.
    starts: each file's interval starts (the segment start, then its keyposes), ascending."""

    samples: list[tuple[int, int, int]]
    starts: list[np.ndarray]

    def history(self, fi: int, s: int, n: int) -> list[int]:
        """The ``n`` frames whose gripper poses a sample observed at frame ``s`` of file ``fi`` carries,
        oldest first, ``s`` last: as 3DDA's CALVIN dataset gives them, the file's previous interval
        starts, the earliest repeated where there are fewer."""
        frames = [s]
        if n > 1:
            starts = self.starts[fi]
            frames = starts[starts < s][-(n - 1):].tolist() + [s]
            frames = [frames[0]] * (n - len(frames)) + frames
        return frames


def build_sample_index(root: str | os.PathLike, files: list[str], observations: str) -> SampleIndex:
    """The samples of ``files`` (relative to ``root``) under ``observations`` (``DatasetConfig``):

    "keyposes": one per keypose interval, observed at its start; "frames": one per frame, each aimed
    at its interval's end; "mixed": every frame once, and each interval start once more per frame of
    its interval (so about half the draws are interval starts)."""
    if observations not in OBSERVATIONS:
        raise ValueError(f"observations must be one of {', '.join(OBSERVATIONS)}; got {observations!r}")
    samples: list[tuple[int, int, int]] = []
    starts: list[np.ndarray] = []
    for fi, name in enumerate(files):
        with h5py.File(Path(root) / name, "r") as h:
            keys = h["keyposes"][:]
        intervals = sample_intervals(keys)
        starts.append(np.array([s for s, _ in intervals], dtype=np.int64))
        if observations == "frames":
            samples += [(fi, t, e) for s, e in intervals for t in range(s, e)]
        elif observations == "mixed":
            samples += [(fi, t, e) for s, e in intervals for t in [s] * (e - s) + list(range(s, e))]
        else:
            samples += [(fi, s, e) for s, e in intervals]
    return SampleIndex(samples, starts)
