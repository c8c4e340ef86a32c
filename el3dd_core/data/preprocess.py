"""``el3dd preprocess``: a CALVIN split -> one h5 file per annotated segment + meta.json.

One code path for real CALVIN data and ``collect`` output. Camera parameters come from CALVIN's
fixed static camera and the rigid gripper camera (``calvin_scene.py``; the gripper camera's pose
from robot_obs: ``sim/cameras.py``), so no simulator is needed.
The schema is documented in ``docs/data-format.md``; ``SCHEMA_VERSION`` changes with it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from el3dd_core.data.embeddings import embedding_file, write_embeddings
from el3dd_core.data.calvin_split import DataError, Segment, check_task, read_frame, read_segments, resolve_split, scene_of
from el3dd_core.geometry.trajectory import (GRIPPER_INTERPOLATIONS, KEYPOSE_RULES, KEYPOSE_STARTS, ROTATION_INTERPOLATIONS,
                                            TARGET_SOURCES, keyposes, sample_intervals, sample_targets)
from el3dd_core.calvin_scene import GRIPPER, STATIC, STATIC_T_WORLD_CAM
from el3dd_core.io import atomic_path, write_json
from el3dd_core.sim.cameras import gripper_pose

SCHEMA_VERSION = 1
IMAGE_KEYS = ("rgb_static", "rgb_gripper", "depth_static", "depth_gripper")
VECTOR_KEYS = ("robot_obs", "scene_obs", "actions", "rel_actions")


@dataclass
class PreprocessConfig:
    """targets: what the trajectory targets resample: "actions" (the commanded absolute poses, which
    is what a policy's output is executed as) or "states" (3DDA: the observed TCP poses, which lag
    the commands and stop one step short of each segment's success). See ``sample_targets``.
    keypose_start: "3dda" (as 3DDA: no gap from a segment's first frame) or "gap" (also no acceleration
    keypose within 5 frames of a segment's first frame). See ``keyposes``: from rest, without the gap
    the first sample of a segment is a step of a few centimetres.
    keypose_rule: which acceleration peaks become keyposes: "largest-peaks" (el3dd's reading of 3DDA's
    rule, largest first; the default, with which the desk recipe was measured) or "3dda" (3D Diffuser
    Actor's ``keypoint_discovery`` exactly: in time order, each peak 5 frames after the last kept).
    See ``keyposes``.
    gripper_interpolation: the gripper targets between frames: "step" (0/1, the default) or "linear"
    (3DDA: fractional between a change's two frames). See ``resample``.
    rotation_interpolation: the rotation targets between frames: "slerp" (the default) or
    "euler-spline" (3DDA: a cubic spline through each recorded Euler angle). See ``resample``.
    With ``targets="states"``, ``keypose_rule="3dda"``, ``gripper_interpolation="linear"`` and
    ``rotation_interpolation="euler-spline"`` the targets are computed as 3DDA computes its CALVIN ones.
    Every one of these is written to meta.json and each episode, and resuming with others is refused."""

    split: str = "training"
    num_poses: int = 20  # resampled poses per keypose-to-keypose trajectory, the first then dropped
    skip_bad: bool = False
    compression: str = "lzf"
    targets: str = "actions"
    keypose_start: str = "3dda"
    keypose_rule: str = "largest-peaks"
    gripper_interpolation: str = "step"
    rotation_interpolation: str = "slerp"

    def __post_init__(self):
        if self.split not in ("training", "validation"):
            raise DataError(f"--split must be training or validation, got {self.split!r}")
        if not 3 <= self.num_poses <= 200:
            raise DataError(f"--num-poses must be in 3..200, got {self.num_poses}")
        if self.compression not in ("lzf", "gzip", "none"):
            raise DataError(f"--compression must be lzf, gzip or none, got {self.compression!r}")
        if self.targets not in TARGET_SOURCES:
            raise DataError(f"--targets must be {' or '.join(TARGET_SOURCES)}, got {self.targets!r}")
        if self.keypose_start not in KEYPOSE_STARTS:
            raise DataError(f"--keypose-start must be {' or '.join(KEYPOSE_STARTS)}, got {self.keypose_start!r}")
        if self.keypose_rule not in KEYPOSE_RULES:
            raise DataError(f"--keypose-rule must be {' or '.join(KEYPOSE_RULES)}, got {self.keypose_rule!r}")
        if self.gripper_interpolation not in GRIPPER_INTERPOLATIONS:
            raise DataError(f"--gripper-interpolation must be {' or '.join(GRIPPER_INTERPOLATIONS)}, "
                            f"got {self.gripper_interpolation!r}")
        if self.rotation_interpolation not in ROTATION_INTERPOLATIONS:
            raise DataError(f"--rotation-interpolation must be {' or '.join(ROTATION_INTERPOLATIONS)}, "
                            f"got {self.rotation_interpolation!r}")

    def settings(self) -> dict:
        """The settings that change what is written, by their meta.json / summary keys."""
        return {"num_poses": self.num_poses, "targets": self.targets, "keypose_start": self.keypose_start,
                "keypose_rule": self.keypose_rule, "gripper_interpolation": self.gripper_interpolation,
                "rotation_interpolation": self.rotation_interpolation}


# Each setting's CLI flag, and the value that data written before the setting existed was made with.
_SETTINGS = {"num_poses": ("--num-poses", None), "targets": ("--targets", "states"),
             "keypose_start": ("--keypose-start", "3dda"), "keypose_rule": ("--keypose-rule", "largest-peaks"),
             "gripper_interpolation": ("--gripper-interpolation", "step"),
             "rotation_interpolation": ("--rotation-interpolation", "slerp")}


@dataclass
class SegmentStats:
    frames: int = 0
    rel_min: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    rel_max: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))


def episode_path(dst: Path, seg: Segment) -> Path:
    return dst / "episodes" / f"ann_{seg.index:06d}.h5"


def write_segment(split_dir: Path, dst: Path, seg: Segment, cfg: PreprocessConfig) -> dict:
    """Read, validate and write one segment atomically; returns its summary for meta.json."""
    check_task(seg, split_dir)
    frames = [read_frame(split_dir, f) for f in range(seg.start, seg.end + 1)]
    stack = {k: np.stack([f[k] for f in frames]) for k in IMAGE_KEYS + VECTOR_KEYS}
    robot = stack["robot_obs"]
    keys = keyposes(robot[:, :3], robot[:, 14] > 0, start=cfg.keypose_start, rule=cfg.keypose_rule)
    t = len(frames)
    static_K = np.broadcast_to(STATIC.intrinsics, (t, 3, 3))
    gripper_K = np.broadcast_to(GRIPPER.intrinsics, (t, 3, 3))
    static_T = np.broadcast_to(STATIC_T_WORLD_CAM, (t, 4, 4))
    gripper_T = np.stack([gripper_pose(r) for r in robot])
    comp = None if cfg.compression == "none" else cfg.compression
    out = episode_path(dst, seg)
    with atomic_path(out, ".h5") as tmp:
        with h5py.File(tmp, "w") as h:
            h.attrs.update({
                "schema_version": SCHEMA_VERSION, "task": seg.task, "instruction": seg.instruction,
                "scene": scene_of(split_dir, seg.start), "annotation_index": seg.index, "source": str(split_dir),
                "start_frame": seg.start, "end_frame": seg.end,
            })
            for k in IMAGE_KEYS:
                h.create_dataset(k, data=stack[k], chunks=(1,) + stack[k].shape[1:], compression=comp)
            for k in VECTOR_KEYS:
                h.create_dataset(k, data=stack[k].astype(np.float64))
            h.create_dataset("intrinsics_static", data=static_K)
            h.create_dataset("intrinsics_gripper", data=gripper_K)
            h.create_dataset("T_world_cam_static", data=static_T)
            h.create_dataset("T_world_cam_gripper", data=gripper_T)
            h.create_dataset("frame_ids", data=np.arange(seg.start, seg.end + 1, dtype=np.int64))
            h.create_dataset("keyposes", data=keys)
            # Training targets, precomputed so that a training step only reads them.
            pairs = sample_intervals(keys)
            targets = [sample_targets(robot, a, b, cfg.num_poses, stack["actions"], cfg.targets,
                                      gripper_interpolation=cfg.gripper_interpolation,
                                      rotation_interpolation=cfg.rotation_interpolation) for a, b in pairs]
            g = h.create_group("targets")
            g.attrs["num_poses"] = cfg.num_poses
            g.attrs["source"] = cfg.targets
            g.attrs["keypose_start"] = cfg.keypose_start
            g.attrs["keypose_rule"] = cfg.keypose_rule
            g.attrs["gripper_interpolation"] = cfg.gripper_interpolation
            g.attrs["rotation_interpolation"] = cfg.rotation_interpolation
            g.create_dataset("start", data=np.array([a for a, _ in pairs], dtype=np.int64))
            g.create_dataset("end", data=np.array([b for _, b in pairs], dtype=np.int64))
            for k in ("trajectory", "open", "abs_xyz"):
                g.create_dataset(k, data=np.stack([tg[k] for tg in targets]).astype(np.float32))
    rel = np.concatenate([tg["trajectory"][:, :3] for tg in targets]) if targets else np.zeros((1, 3))
    lo, hi = rel.min(0), rel.max(0)
    return {"index": seg.index, "file": str(out.relative_to(dst)), "frames": t, "task": seg.task, **cfg.settings(),
            "instruction": seg.instruction, "keyposes": len(keys), "rel_min": lo.tolist(), "rel_max": hi.tolist(),
            "actions_sum": stack["actions"].sum(0).tolist(), "actions_sq": (stack["actions"] ** 2).sum(0).tolist(),
            "actions_min": stack["actions"].min(0).tolist(), "actions_max": stack["actions"].max(0).tolist()}


def _summary_path(dst: Path, seg: Segment) -> Path:
    return dst / ".segments" / f"ann_{seg.index:06d}.json"


def preprocess(src: str | os.PathLike, dst: str | os.PathLike, cfg: PreprocessConfig, workers: int = 1,
               on_segment: Callable[[dict], None] | None = None, text_encoders: tuple = ()) -> dict:
    """Convert a split; finished segments (h5 + summary present) are not redone. Returns meta.

    ``text_encoders`` (loaded encoder objects) embed every unique instruction once, stored in
    ``dst/embeddings/``.
    """
    split_dir = resolve_split(Path(src), cfg.split)
    dst = Path(dst)
    meta_path = dst / "meta.json"
    if meta_path.exists():
        have = json.loads(meta_path.read_text())
        if have.get("source") != str(split_dir.resolve()):
            raise DataError(f"{dst}: holds data preprocessed from {have.get('source')}; choose another --out")
        _check_settings(dst, have, cfg)
    segments = read_segments(split_dir)
    if not segments:
        raise DataError(f"{split_dir}: has no language annotations")
    summaries, bad = {}, []
    todo = []
    for seg in segments:
        sp = _summary_path(dst, seg)
        if sp.exists() and episode_path(dst, seg).exists():
            summaries[seg.index] = json.loads(sp.read_text())
            _check_settings(dst, summaries[seg.index], cfg)
            if on_segment:
                on_segment(summaries[seg.index])
        else:
            todo.append(seg)

    def done(seg: Segment, result: dict | str) -> None:
        if isinstance(result, str):
            if not cfg.skip_bad:
                raise DataError(result)
            bad.append({"index": seg.index, "problem": result})
            result = {"index": seg.index, "bad": result}
        else:
            write_json(_summary_path(dst, seg), result)
            summaries[seg.index] = result
        if on_segment:
            on_segment(result)

    if workers <= 1:
        for seg in todo:
            done(seg, _convert(split_dir, dst, seg, cfg))
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as pool:
            futures = [(seg, pool.submit(_convert, split_dir, dst, seg, cfg)) for seg in todo]
            for seg, fut in futures:
                done(seg, fut.result())
    meta = _meta(split_dir, dst, cfg, [summaries[i] for i in sorted(summaries)], bad)
    paraphrases = write_paraphrases(split_dir, dst, [summaries[i] for i in sorted(summaries)])
    texts = sorted({summaries[i]["instruction"] for i in summaries} | {t for ts in paraphrases.values() for t in ts})
    meta["embeddings"] = [embedding_file(dst, enc.encoder_id).stem for enc in text_encoders]
    for enc in text_encoders:
        write_embeddings(dst, enc, texts)
    write_json(meta_path, meta)
    return meta


def write_paraphrases(split_dir: Path, dst: Path, summaries: list[dict]) -> dict[str, list[str]]:
    """``dst/paraphrases.json``: each task's training sentences, which ``train-ldm --instructions
    paraphrases`` draws from (every one is embedded beside the recorded instructions).

    For a CALVIN split they are the annotations it holds for that task. For a split collected from
    the built-in desk (it has ``collect.json``) they are also all of the training sentences of the
    set it was annotated with (``collect --instructions``: CALVIN's training sentences, or the desk's
    own paraphrases; a manifest without the field was annotated with the desk's), so a collection
    that drew only some of a task's sentences still trains on all of them. The evaluation sentences
    of either set are never among them.
    """
    tasks: dict[str, set[str]] = {}
    for s in summaries:
        tasks.setdefault(s["task"], set()).add(s["instruction"])
    source = "annotations"
    manifest = split_dir / "collect.json"
    if manifest.exists():
        from el3dd_core.tasks.instructions import training_sentences

        try:
            which = json.loads(manifest.read_text()).get("instructions", "desk")
        except json.JSONDecodeError as e:
            raise DataError(f"{manifest}: not valid JSON ({e.msg})") from None
        source = f"annotations + the {which} training sentences"
        extra = training_sentences(which)
        for task, sentences in tasks.items():
            sentences.update(extra.get(task, ()))
    out = {t: sorted(v) for t, v in sorted(tasks.items())}
    write_json(dst / "paraphrases.json", {"source": source, "tasks": out})
    return out


def _check_settings(dst: Path, have: dict, cfg: PreprocessConfig) -> None:
    """Resuming must not mix targets of two settings in one dataset."""
    want = cfg.settings()
    # Data written before an option existed was made the only way there was then.
    got = {k: have.get(k, want[k] if before is None else before) for k, (_, before) in _SETTINGS.items()}
    got["num_poses"] = int(got["num_poses"])
    differ = [k for k in _SETTINGS if got[k] != want[k]]
    if differ:
        def flags(values: dict, keys) -> str:
            return " ".join(f"{_SETTINGS[k][0]} {values[k]}" for k in keys)

        raise DataError(f"{dst}: holds data preprocessed with {flags(got, differ)}, not {flags(want, differ)}; "
                        f"choose another --out, or resume with its settings ({flags(got, _SETTINGS)})")


def _convert(split_dir: Path, dst: Path, seg: Segment, cfg: PreprocessConfig) -> dict | str:
    try:
        return write_segment(split_dir, dst, seg, cfg)
    except DataError as e:
        return str(e)


def _meta(split_dir: Path, dst: Path, cfg: PreprocessConfig, summaries: list[dict], bad: list[dict]) -> dict:
    frames = sum(s["frames"] for s in summaries)
    lo = np.min([s["rel_min"] for s in summaries], axis=0) if summaries else np.zeros(3)
    hi = np.max([s["rel_max"] for s in summaries], axis=0) if summaries else np.zeros(3)
    a_sum = np.sum([s["actions_sum"] for s in summaries], axis=0) if summaries else np.zeros(7)
    a_sq = np.sum([s["actions_sq"] for s in summaries], axis=0) if summaries else np.zeros(7)
    mean = a_sum / max(frames, 1)
    instructions: dict[str, dict] = {}
    for s in summaries:
        entry = instructions.setdefault(s["instruction"], {"task": s["task"], "segments": []})
        entry["segments"].append(s["index"])
    write_json(dst / "instructions.json", instructions)
    return {
        "schema_version": SCHEMA_VERSION, "source": str(split_dir.resolve()), "split": cfg.split,
        **cfg.settings(),
        "segments": len(summaries), "frames": frames,
        "files": [s["file"] for s in summaries], "bad_segments": bad,
        # Relative-to-gripper trajectory bounds padded by 1 cm, as 3DDA pads its CALVIN bounds.
        "position_bounds": {"min": (lo - 0.01).tolist(), "max": (hi + 0.01).tolist()},
        "action_stats": {"mean": mean.tolist(), "std": np.sqrt(np.maximum(a_sq / max(frames, 1) - mean**2, 0)).tolist(),
                         "min": np.min([s["actions_min"] for s in summaries], axis=0).tolist() if summaries else [],
                         "max": np.max([s["actions_max"] for s in summaries], axis=0).tolist() if summaries else []},
        "tasks": sorted({s["task"] for s in summaries}),
    }
