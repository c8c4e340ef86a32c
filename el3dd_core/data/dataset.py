"""Training samples from preprocessed h5 episodes, read lazily.

One sample per (segment, keypose interval): the observation at frame ``s`` (the segment start or a
keypose; with ``observations="frames"`` every frame, with ``"mixed"`` both) and the trajectory from
``s`` to the next keypose, resampled to ``num_poses - 1`` poses relative to the current gripper
(3DDA's targets). ``EpisodeDataset`` composes three pieces: ``sample_index`` (which frame each sample
observes), ``episode_reader`` (the h5 files, read on demand through a bounded pool of handles, and the
memory cache) and ``transforms`` (depth lifted to world points on tensors, one vectorised op per
camera; the resizes; the rescale augmentation).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.embeddings import read_embeddings
from el3dd_core.data.episode_reader import EpisodeReader
from el3dd_core.data.sample_index import OBSERVATIONS, SampleIndex, build_sample_index
from el3dd_core.data.transforms import camera_frame, intrinsic_relative, lift_depth, rescale, to_model_size
from el3dd_core.geometry.trajectory import gripper_state, rotations_from_relative, sample_targets

# What other modules import from here; lift_depth, intrinsic_relative (transforms) and OBSERVATIONS
# (sample_index) are re-exported.
__all__ = ["INSTRUCTIONS", "OBSERVATIONS", "DatasetConfig", "EpisodeDataset", "intrinsic_relative", "lift_depth",
           "read_paraphrases"]

INSTRUCTIONS = ("recorded", "paraphrases")


@dataclass
class DatasetConfig:
    """How samples are cut from the episodes.

    image_size: every camera is resized to ``resize`` px, then cropped to rows/cols ``crop``.
    augment: ``"none"`` or ``"rescale"`` (3DDA's joint random rescale of RGB and points).
    embeddings: names of files in ``DST/embeddings/`` (without .h5) to attach per sample.
    feature_cache: a backbone id under ``DST/features/``: samples then carry its cached features
        (``features``: level -> (n_cameras, C, h, w)) instead of ``rgb``. Needs ``augment="none"``.
    observations: ``"keyposes"`` (3DDA: one sample per keypose interval, observed at its start) or
        ``"frames"`` (every frame, each with the trajectory to its next keypose: about 9x the
        samples, and the off-keypose states a policy meets when it replans between keyposes) or
        ``"mixed"`` (every frame once and each interval start as many times as its interval has
        frames: about half the draws are interval starts, where the policy is queried most, and
        half are frames anywhere, the states it reaches when an interval goes imperfectly).
    instructions: "recorded" (3DDA: each sample carries its segment's own instruction) or
        "paraphrases" (every draw carries a sentence drawn uniformly from its task's training
        sentences, ``paraphrases.json`` written by preprocess). Why: a segment was recorded with one
        sentence, so with "recorded" a task's samples see only the few sentences its segments drew,
        and a desk policy solved 13 of 40 first subtasks given a training sentence but 2 of 40 given
        the held-out one (docs/benchmarks.md, 'Desk quality'): it had learnt the sentences, not the task.
    rotation_target: "relative" (3DDA), "world" or "yaw-relative": the frame of the targets' rotations
        (``PolicyConfig.rotation_target``).
    euler_convention: how a "relative" target's Euler difference becomes its 6D rotation
        (``PolicyConfig.euler_convention``): "extrinsic-xyz" (pybullet's, as preprocess stores it) or
        "intrinsic-xyz" (3DDA's Rx Ry Rz: the stored difference is read back and turned that way).
    history: gripper poses per sample (``PolicyConfig.history``), oldest first, the observed one
        last: as 3DDA's CALVIN dataset gives them, the poses at the segment's previous interval
        starts (keyposes), the earliest repeated where there are fewer.
    model_image_size: the policy's input side (``PolicyConfig.image_size``): images and points are
        resized to it here, by the same interpolation the policy applies to larger inputs (per sample;
        it gives what the batched call gives, bit for bit), instead of in every training step. Why:
        the memory cache then keeps samples at that size, a desk-cpu frame in 0.44 MB instead of
        1.2 MB at the 160 px crop, so the same RAM holds 2.8x the frames. None = the crop's size.
    memory_cache_gb: keep the finished images and points of up to this many GB of samples in RAM
        (0 = off), so that each sample is read, decompressed and lifted once rather than once per
        draw: the training loop reads on its own thread, and on a 2-core machine that is about a
        fifth of a desk-cpu step. Samples past the budget are read as usual. The cache keeps frames
        as observed; ``augment`` rescales a copy at every draw. Under torchrun every process keeps its own.
    """

    cameras: tuple[str, ...] = ("static", "gripper")
    resize: int = 200
    crop: tuple[int, int] = (20, 180)
    num_poses: int = 20
    augment: str = "none"
    rescale_range: tuple[float, float] = (0.75, 1.25)
    embeddings: tuple[str, ...] = ()
    feature_cache: str | None = None
    observations: str = "keyposes"
    memory_cache_gb: float = 0.0
    instructions: str = "recorded"
    model_image_size: int | None = None
    rotation_target: str = "relative"
    euler_convention: str = "extrinsic-xyz"
    history: int = 1

    def __post_init__(self):
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history}")
        if self.euler_convention not in ("extrinsic-xyz", "intrinsic-xyz"):
            raise ValueError(f"euler_convention must be 'extrinsic-xyz' or 'intrinsic-xyz', got {self.euler_convention!r}")
        if self.model_image_size is not None and self.model_image_size < 1:
            raise ValueError(f"model_image_size must be >= 1 (or None), got {self.model_image_size}")
        from el3dd_core.geometry.trajectory import ROTATION_TARGETS

        if self.rotation_target not in ROTATION_TARGETS:
            raise ValueError(f"rotation_target must be one of {', '.join(ROTATION_TARGETS)}; got {self.rotation_target!r}")
        if self.instructions not in INSTRUCTIONS:
            raise ValueError(f"instructions must be one of {', '.join(INSTRUCTIONS)}; got {self.instructions!r}")
        if self.memory_cache_gb < 0:
            raise ValueError(f"memory_cache_gb must be >= 0, got {self.memory_cache_gb}")
        if self.feature_cache and self.augment != "none":
            raise ValueError("the feature cache holds features of un-augmented images: use augment='none' with it, "
                             "or train without the cache")
        if not self.cameras or any(c not in ("static", "gripper") for c in self.cameras):
            raise ValueError(f"cameras must be a non-empty subset of static, gripper; got {self.cameras}")
        lo, hi = self.crop
        if not 0 <= lo < hi <= self.resize:
            raise ValueError(f"crop {self.crop} does not fit in resize {self.resize}")
        if self.augment not in ("none", "rescale"):
            raise ValueError(f"augment must be 'none' or 'rescale', got {self.augment!r}")
        if not 0.5 < self.rescale_range[0] <= self.rescale_range[1]:  # a reflected pad must be shorter than the image
            raise ValueError(f"rescale_range must be (lo, hi) with 0.5 < lo <= hi, got {self.rescale_range}")
        if self.observations not in OBSERVATIONS:
            raise ValueError(f"observations must be one of {', '.join(OBSERVATIONS)}; got {self.observations!r}")
        if self.num_poses < 3:
            raise ValueError("num_poses must be >= 3")


class EpisodeDataset(torch.utils.data.Dataset):
    """The samples of ``files`` (default: every episode in ``root/meta.json``) cut as ``cfg`` says.

    Public pieces: ``index`` (the (file, frame, next keypose) of every sample), ``sample_index``,
    ``reader`` (the open files, their small arrays and the memory cache), ``augment_round``.
    """

    def __init__(self, root: str | os.PathLike, cfg: DatasetConfig | None = None, files: list[str] | None = None, seed: int = 0):
        self.root = Path(root)
        self.cfg = cfg or DatasetConfig()
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            raise DataError(f"{self.root}: not a preprocessed el3dd dataset (no meta.json); run el3dd preprocess first")
        self.meta = json.loads(meta_path.read_text())
        self.files = list(files if files is not None else self.meta["files"])
        # Datasets written before the choice existed have state targets (3DDA's).
        self.target_source = self.meta.get("targets", "states")
        # Targets computed here (frames off the interval starts, another num_poses) are filled in
        # between frames as preprocess filled in the stored ones; before the choice: step and slerp.
        self.interpolation = {"gripper_interpolation": self.meta.get("gripper_interpolation", "step"),
                              "rotation_interpolation": self.meta.get("rotation_interpolation", "slerp")}
        self.sample_index: SampleIndex = build_sample_index(self.root, self.files, self.cfg.observations)
        self.embeddings = {}
        for name in self.cfg.embeddings:
            path = self.root / "embeddings" / f"{name}.h5"
            if not path.exists():
                raise DataError(f"{path}: no such embedding file (preprocess with the matching --text-encoders)")
            self.embeddings[name] = read_embeddings(path)
        self.paraphrases: dict[str, list[str]] = {}
        if self.cfg.instructions == "paraphrases":
            self.paraphrases = read_paraphrases(self.root, self.embeddings)
        if self.cfg.feature_cache:
            from el3dd_core.data.feature_cache import cache_path

            missing = [f for f in self.files if not cache_path(self.root, self.cfg.feature_cache, f).exists()]
            if missing:
                raise DataError(f"{cache_path(self.root, self.cfg.feature_cache, missing[0])}: no cached features "
                                f"({len(missing)} episodes lack them; preprocess with --feature-cache)")
        self.seed = seed
        # The augmentation of sample i is drawn from (seed, i, augment_round): the trainer sets the
        # round to the step number, so every step sees fresh draws and a resumed run the same ones.
        self.augment_round = 0
        self.reader = EpisodeReader(self.root, self.files, self.cfg.cameras, self.cfg.num_poses,
                                    self.cfg.feature_cache, self.cfg.memory_cache_gb)

    @property
    def index(self) -> list[tuple[int, int, int]]:
        """(file id into ``files``, observed frame, next keypose) of every sample, in sample order."""
        return self.sample_index.samples

    @property
    def memory_cached(self) -> tuple[int, int]:
        """(frames, bytes) held by the memory cache."""
        return self.reader.cached()

    def __len__(self) -> int:
        return len(self.sample_index.samples)

    def __getitem__(self, i: int) -> dict:
        fi, s, e = self.sample_index.samples[i]
        self.reader.file(fi)  # open, or mark as recently used, before anything is read from it
        small = self.reader.small(fi)
        robot = small["robot_obs"]
        rgb, pts, features = self._observation(fi, s)
        if self.cfg.augment == "rescale":  # after the cache, which keeps the frame as observed
            rgb, pts = rescale(rgb, pts, np.random.default_rng([self.seed, i, self.augment_round]), self.cfg.rescale_range)
        tg = self._targets(small, s, e)
        frames = self.sample_index.history(fi, s, self.cfg.history)
        sample = {
            "pcd": pts,
            "curr_gripper": torch.from_numpy(np.stack([gripper_state(robot[f]) for f in frames])),
            "trajectory": torch.from_numpy(np.asarray(tg["trajectory"], dtype=np.float32)),
            "trajectory_open": torch.from_numpy(np.asarray(tg["open"], dtype=np.float32))[:, None],
            "trajectory_abs_xyz": torch.from_numpy(np.asarray(tg["abs_xyz"], dtype=np.float32)),
            "instruction": small["instruction"], "task": small["task"],
            "frame": s, "next_keypose": e, "file": self.files[fi],
        }
        if rgb is not None:
            sample["rgb"] = rgb
        else:
            sample["features"] = features
        choices = self.paraphrases.get(sample["task"])
        if choices:  # one sentence per draw, shared by every embedding; stream 1 of (seed, i, round)
            rng = np.random.default_rng([self.seed, i, self.augment_round, 1])
            sample["instruction"] = choices[int(rng.integers(len(choices)))]
        for name, (_, feats, masks) in self.embeddings.items():
            text = sample["instruction"]
            if text not in feats:
                raise DataError(f"{self.root / 'embeddings' / name}.h5: has no embedding for {text!r}")
            sample[f"text_{name}"] = torch.from_numpy(feats[text])
            if masks is not None:
                sample[f"text_{name}_mask"] = torch.from_numpy(masks[text])
        return sample

    def _observation(self, fi: int, s: int):
        """(rgb (n_cam, 3, h, w) or None, points (n_cam, 3, h, w), cached features or None) of frame
        ``s`` of file ``fi`` at the model's size: from the memory cache when kept there, else read
        (and kept, within the budget)."""
        kept = self.reader.kept(fi, s)
        if kept is not None and self.cfg.augment == "rescale":  # the rescale writes new tensors: no copy needed
            return kept
        if kept is not None:  # copies: a caller changing a sample in place must not change the cache
            rgb, pts, features = kept
            return (None if rgb is None else rgb.clone(), pts.clone(),
                    None if features is None else {k: v.clone() for k, v in features.items()})
        rgb, pts, features = self._read_observation(fi, s)
        rgb, pts = to_model_size(rgb, pts, self.cfg.model_image_size)
        if self.reader.caching:
            self.reader.keep(fi, s, rgb, pts, features)
        return rgb, pts, features

    def _read_observation(self, fi: int, s: int):
        """Frame ``s`` of the open file ``fi`` read from disk, at the crop's size."""
        small, data = self.reader.small(fi), self.reader.datasets(fi)
        with_rgb = not self.cfg.feature_cache
        rgbs, ptss = zip(*(camera_frame(data[f"rgb_{cam}"][s] if with_rgb else None, data[f"depth_{cam}"][s],
                                        small[f"K_{cam}"][s : s + 1], small[f"T_{cam}"][s : s + 1],
                                        self.cfg.resize, self.cfg.crop)
                           for cam in self.cfg.cameras))
        if with_rgb:
            return torch.stack(rgbs), torch.stack(ptss), None
        return None, torch.stack(ptss), self.reader.features(fi, s)

    def _targets(self, small: dict, s: int, e: int) -> dict:
        """trajectory, open and abs_xyz from frame ``s`` to keypose ``e``: preprocess's stored targets
        where it stored them (keypose starts, the same ``num_poses``), else computed here."""
        robot = small["robot_obs"]
        if "targets" in small and s in small["targets"]:
            j = small["targets"][s]
            tg = {k: v[j] for k, v in small["target_arrays"].items()}
            if self.cfg.rotation_target != "relative":  # preprocess stores relative rotations
                traj = np.asarray(tg["trajectory"], dtype=np.float64)
                turned = rotations_from_relative(traj[:, 3:], robot[s, 3:6], self.cfg.rotation_target)
                tg = {**tg, "trajectory": np.concatenate([traj[:, :3], turned], -1)}
        else:
            tg = sample_targets(robot, s, e, self.cfg.num_poses, small["actions"], self.target_source, self.cfg.rotation_target,
                                **self.interpolation)
        if self.cfg.rotation_target == "relative" and self.cfg.euler_convention == "intrinsic-xyz":
            tg = {**tg, "trajectory": intrinsic_relative(np.asarray(tg["trajectory"], dtype=np.float64))}
        return tg


def read_paraphrases(root: Path, embeddings: dict) -> dict[str, list[str]]:
    """task -> training sentences from ``root/paraphrases.json``, each checked to have every embedding."""
    path = root / "paraphrases.json"
    if not path.exists():
        raise DataError(f"{path}: missing (datasets preprocessed by older versions have none); run el3dd "
                        f"preprocess again with the same --out, which only adds it, or train with instructions recorded (--set instructions=recorded)")
    try:
        tasks = json.loads(path.read_text())["tasks"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DataError(f"{path}: not a paraphrase table ({type(e).__name__}: {e})") from None
    for name, (_, feats, _) in embeddings.items():
        lacking = sorted({t for ts in tasks.values() for t in ts} - set(feats))
        if lacking:
            raise DataError(f"{root / 'embeddings' / name}.h5: has no embedding for the paraphrase {lacking[0]!r} "
                            f"({len(lacking)} missing); run el3dd preprocess again with the same --out")
    return {t: list(ts) for t, ts in tasks.items()}
