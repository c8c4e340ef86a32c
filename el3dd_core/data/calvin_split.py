"""Reading a CALVIN split folder (real CALVIN ``task_*/training|validation`` or a ``collect`` output).

Every problem is raised as ``DataError`` naming the file and the problem in one line, so the
CLI can report it (or skip the segment with ``--skip-bad``).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from el3dd_core.data.safe_npy import UnsafeNpyError, load_pickled_object
from el3dd_core.tasks.symbolic import TASK_NAMES

FRAME_KEYS = {
    "rgb_static": ((200, 200, 3), np.uint8),
    "rgb_gripper": ((84, 84, 3), np.uint8),
    "depth_static": ((200, 200), None),
    "depth_gripper": ((84, 84), None),
    "actions": ((7,), None),
    "rel_actions": ((7,), None),
    "robot_obs": ((15,), None),
    "scene_obs": ((24,), None),
}


class DataError(ValueError):
    """Bad input data; the message names the file and the problem."""


@dataclass(frozen=True)
class Segment:
    """One language-annotated window of a split."""

    index: int
    start: int
    end: int  # inclusive
    task: str
    instruction: str


def resolve_split(src: Path, split: str) -> Path:
    """``src`` itself when it holds the split files, else ``src/split``."""
    src = Path(src)
    for cand in (src, src / split):
        if (cand / "lang_annotations" / "auto_lang_ann.npy").exists():
            return cand
    if not src.exists():
        raise DataError(f"{src}: no such folder")
    raise DataError(f"{src}: not a CALVIN split (no lang_annotations/auto_lang_ann.npy here or in {split}/)")


def _load_pickle_npy(path: Path):
    """CALVIN's annotation/scene files are pickled numpy objects: read by a restricted unpickler
    that admits only arrays, dicts, lists, strings and numbers, so a crafted file runs no code."""
    try:
        return load_pickled_object(path)
    except UnsafeNpyError as e:
        raise DataError(str(e)) from None
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user-facing problem
        raise DataError(f"{path}: cannot be read ({type(e).__name__}: {e})") from None


def read_segments(split_dir: Path) -> list[Segment]:
    path = split_dir / "lang_annotations" / "auto_lang_ann.npy"
    ann = _load_pickle_npy(path)
    try:
        sentences, tasks, windows = ann["language"]["ann"], ann["language"]["task"], ann["info"]["indx"]
    except (KeyError, TypeError):
        raise DataError(f"{path}: missing language.ann / language.task / info.indx") from None
    if not (len(sentences) == len(tasks) == len(windows)):
        raise DataError(f"{path}: language.ann, language.task and info.indx have different lengths")
    out = []
    for i, (s, t, (a, b)) in enumerate(zip(sentences, tasks, windows)):
        if int(b) < int(a):
            raise DataError(f"{path}: annotation {i} has an empty window {a}..{b}")
        out.append(Segment(i, int(a), int(b), str(t), str(s)))
    return out


def check_task(seg: Segment, split_dir: Path) -> None:
    if seg.task not in TASK_NAMES:
        raise DataError(f"{split_dir / 'lang_annotations' / 'auto_lang_ann.npy'}: annotation {seg.index} has unknown task {seg.task!r}")


def scene_of(split_dir: Path, frame: int) -> str:
    path = split_dir / "scene_info.npy"
    if not path.exists():
        return "unknown"
    info = _load_pickle_npy(path)
    for name, (a, b) in info.items():
        if int(a) <= frame <= int(b):
            return str(name)
    return "unknown"


def frame_path(split_dir: Path, frame: int) -> Path:
    return split_dir / f"episode_{frame:07d}.npz"


def read_frame(split_dir: Path, frame: int) -> dict[str, np.ndarray]:
    """One frame's arrays, validated: keys, shapes, dtypes, finite values."""
    path = frame_path(split_dir, frame)
    if not path.exists():
        raise DataError(f"{path}: missing frame (an annotation window points at it)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing keys {', '.join(missing)}")
            data = {k: z[k] for k in FRAME_KEYS}
    except DataError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise DataError(f"{path}: corrupt or truncated npz ({type(e).__name__})") from None
    for k, (shape, dtype) in FRAME_KEYS.items():
        if data[k].shape != shape:
            raise DataError(f"{path}: {k} has shape {data[k].shape}, expected {shape}")
        if dtype is not None and data[k].dtype != dtype:
            raise DataError(f"{path}: {k} has dtype {data[k].dtype}, expected {np.dtype(dtype)}")
        if dtype is None and not np.all(np.isfinite(data[k])):
            raise DataError(f"{path}: {k} holds NaN or inf")
    return data
