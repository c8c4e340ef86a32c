"""Training samples from preprocessed h5 episodes, read lazily.

One sample per (segment, keypose interval): the observation at frame ``s`` (the segment start or
a keypose; with ``observations="frames"`` every frame, with ``"mixed"`` both) and the trajectory from ``s`` to the next keypose, resampled to ``num_poses - 1`` poses
relative to the current gripper (3DDA's targets). Memory stays bounded: only the index
(file, frame pairs) is held; frames are read on demand, each worker opening its own h5 handles.
Depth is lifted to world points here, on tensors, in one vectorised op per camera.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.embeddings import read_embeddings
from el3dd_core.encoders.image import prepare_rgb
from el3dd_core.geometry.trajectory import gripper_state, rotations_from_relative, sample_intervals, sample_targets


OBSERVATIONS = ("keyposes", "frames", "mixed")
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


def lift_depth(depth: torch.Tensor, K: torch.Tensor, T_world_cam: torch.Tensor) -> torch.Tensor:
    """(B, H, W) metric depth -> (B, 3, H, W) world points; pybullet/CALVIN camera conventions."""
    b, h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
    fx, fy, cx, cy = K[:, 0, 0, None, None], K[:, 1, 1, None, None], K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    x = (u - cx) * depth / fx
    y = -(v - cy) * depth / fy
    cam = torch.stack([x, y, -depth, torch.ones_like(depth)], dim=1).reshape(b, 4, -1)
    return (T_world_cam.to(depth.dtype) @ cam)[:, :3].reshape(b, 3, h, w)


def intrinsic_relative(traj: np.ndarray) -> np.ndarray:
    """(P, 9) relative targets (xyz, 6D of the wrapped Euler difference under pybullet's convention)
    -> the same difference turned into a rotation by 3DDA's Rx Ry Rz."""
    from el3dd_core.geometry.rotations import intrinsic_xyz_to_matrix, matrix_to_6d, matrix_to_euler, sixd_to_matrix

    delta = matrix_to_euler(sixd_to_matrix(traj[:, 3:]))
    return np.concatenate([traj[:, :3], matrix_to_6d(intrinsic_xyz_to_matrix(delta))], -1)


class EpisodeDataset(torch.utils.data.Dataset):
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
        self.index: list[tuple[int, int, int]] = []
        self.starts: list[np.ndarray] = []  # each file's interval starts: where its history poses come from
        for fi, name in enumerate(self.files):
            with h5py.File(self.root / name, "r") as h:
                keys = h["keyposes"][:]
            intervals = sample_intervals(keys)
            self.starts.append(np.array([s for s, _ in intervals], dtype=np.int64))
            if self.cfg.observations == "frames":
                self.index += [(fi, t, e) for s, e in intervals for t in range(s, e)]
            elif self.cfg.observations == "mixed":
                self.index += [(fi, t, e) for s, e in intervals for t in [s] * (e - s) + list(range(s, e))]
            else:
                self.index += [(fi, s, e) for s, e in intervals]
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
        self._handles: dict[int, h5py.File] = {}  # open files, least recently used first
        self._datasets: dict[int, dict] = {}  # their image/depth datasets (and feature-cache file)
        self._small: dict[int, dict] = {}  # per-file vectors and camera parameters (a few kB each), kept
        self._pid = None
        self._max_open = self._pool_size()
        # (file, frame) -> (rgb or None, points, features or None) (see memory_cache_gb); keyed by
        # frame, not sample index, so that a frame several samples share ("mixed") is kept once
        self._memory: dict[tuple[int, int], tuple] = {}
        self._memory_bytes = 0
        self._memory_limit = int(self.cfg.memory_cache_gb * 2**30)

    @property
    def memory_cached(self) -> tuple[int, int]:
        """(frames, bytes) held by the memory cache."""
        return len(self._memory), self._memory_bytes

    def __len__(self) -> int:
        return len(self.index)

    # Open h5 files kept at once when not all of them can be. Closing a file costs in proportion to
    # the files open (HDF5: ~2 ms with 64 open, ~18 ms with 512), so there are two regimes: every
    # file stays open when the descriptor limit allows it (no close ever), else a small pool.
    # Handles are opened without a chunk cache: every chunk is one frame, read once per sample.
    SMALL_POOL = 64

    def _pool_size(self) -> int:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        per_file = 2 if self.cfg.feature_cache else 1
        fits = soft == resource.RLIM_INFINITY or len(self.files) * per_file <= soft // 2
        return max(len(self.files), 1) if fits else self.SMALL_POOL

    def _file(self, fi: int) -> h5py.File:
        """The open handle of file ``fi``; its small per-file arrays are in ``self._small[fi]``.

        The small arrays (robot states, actions, stored targets, camera parameters: a few kB per
        file) are read once and kept for the dataset's lifetime, even when the handle is closed."""
        if self._pid != os.getpid():  # a DataLoader worker: never share h5 handles across processes
            self._handles, self._datasets, self._pid = {}, {}, os.getpid()
        h = self._handles.get(fi)
        if h is not None:
            self._handles[fi] = self._handles.pop(fi)  # most recently used last
            return h
        if len(self._handles) >= self._max_open:  # bound file descriptors: close the least recently used
            self._close(next(iter(self._handles)))
        h = self._handles[fi] = h5py.File(self.root / self.files[fi], "r", rdcc_nbytes=0)
        handles = {}
        for cam in self.cfg.cameras:
            handles[f"rgb_{cam}"], handles[f"depth_{cam}"] = h[f"rgb_{cam}"], h[f"depth_{cam}"]
        if self.cfg.feature_cache:
            from el3dd_core.data.feature_cache import cache_path

            handles["cache"] = h5py.File(cache_path(self.root, self.cfg.feature_cache, self.files[fi]), "r", rdcc_nbytes=0)
        self._datasets[fi] = handles
        if fi not in self._small:
            self._small[fi] = self._read_small(h, handles)
        return h

    def _close(self, fi: int) -> None:
        """Close file ``fi`` by its id. ``h5py.File.close()`` would first look up the file's open
        objects; we hold none but the dataset handles dropped here, so the lookup is skipped. (The
        close itself still costs in proportion to the files open: hence ``_pool_size``.)"""
        data = self._datasets.pop(fi, {})
        cache = data.pop("cache", None)
        data.clear()
        self._handles.pop(fi).id.close()
        if cache is not None:
            cache.id.close()

    def _read_small(self, h: h5py.File, handles: dict) -> dict:
        small = {"robot_obs": h["robot_obs"][:], "actions": h["actions"][:], "instruction": str(h.attrs["instruction"]),
                 "task": str(h.attrs["task"])}
        t = h.get("targets")
        if t is not None and int(t.attrs["num_poses"]) == self.cfg.num_poses:  # else recomputed per sample
            small["targets"] = {int(a): j for j, a in enumerate(t["start"][:])}
            small["target_arrays"] = {k: t[k][:] for k in ("trajectory", "open", "abs_xyz")}
        for cam in self.cfg.cameras:
            small[f"K_{cam}"] = torch.from_numpy(h[f"intrinsics_{cam}"][:]).float()
            small[f"T_{cam}"] = torch.from_numpy(h[f"T_world_cam_{cam}"][:]).float()
        if "cache" in handles:
            small["cache_rows"] = {int(t): j for j, t in enumerate(handles["cache"]["frames"][:])}
        return small

    def _camera(self, data: dict, small: dict, cam: str, t: int) -> tuple[torch.Tensor | None, torch.Tensor]:
        """(rgb (3, h, w) or None when features are cached, world points (3, h, w)) of one camera."""
        size, (lo, hi) = self.cfg.resize, self.cfg.crop
        rgb = None if "cache" in data else prepare_rgb(data[f"rgb_{cam}"][t], size, (lo, hi))
        depth = torch.from_numpy(data[f"depth_{cam}"][t].astype(np.float32))[None]
        pts = lift_depth(depth, small[f"K_{cam}"][t : t + 1], small[f"T_{cam}"][t : t + 1])
        if pts.shape[-1] != size:
            pts = F.interpolate(pts, size=(size, size), mode="nearest")
        return rgb, pts[0, :, lo:hi, lo:hi]

    def _rescale(self, rgb: torch.Tensor, pts: torch.Tensor, rng: np.random.Generator):
        """3DDA's augmentation: the same random rescale of RGB and points, cropped/padded back. It runs
        at the model's input size, after the memory cache, so that an augmented hour keeps the cache
        (a hit costs two small interpolations, which write new tensors, instead of a read, a decode and a lift)."""
        n, _, h, w = rgb.shape
        s = rng.uniform(*self.cfg.rescale_range)
        nh, nw = max(8, int(round(h * s))), max(8, int(round(w * s)))
        rgb = F.interpolate(rgb, size=(nh, nw), mode="bilinear", align_corners=False)
        pts = F.interpolate(pts, size=(nh, nw), mode="nearest")
        if s >= 1:
            y, x = int(rng.integers(nh - h + 1)), int(rng.integers(nw - w + 1))
            return rgb[..., y : y + h, x : x + w], pts[..., y : y + h, x : x + w]
        # Reflected, as 3DDA pads: zeros would put a wall of fake points at the world's origin.
        pad = (0, w - nw, 0, h - nh)
        return F.pad(rgb, pad, mode="reflect"), F.pad(pts, pad, mode="reflect")

    def _observation(self, data: dict, small: dict, s: int):
        """(rgb (n_cam, 3, h, w) or None, points (n_cam, 3, h, w), cached features or None) of frame s."""
        rgbs, ptss = zip(*(self._camera(data, small, c, s) for c in self.cfg.cameras))
        if rgbs[0] is not None:
            return torch.stack(rgbs), torch.stack(ptss), None
        c, row = data["cache"], small["cache_rows"][s]
        features = {lv: torch.stack([torch.from_numpy(c[f"{cam}/{lv}"][row]).float() for cam in self.cfg.cameras])
                    for lv in c.attrs["levels"]}
        return None, torch.stack(ptss), features

    def _to_model_size(self, rgb, pts):
        """Images (bilinear) and points (nearest) at ``model_image_size``, as ``DiffuserActor.prepare_inputs``
        resizes a batch."""
        size = self.cfg.model_image_size
        if size is None or pts.shape[-1] == size:
            return rgb, pts
        pts = F.interpolate(pts, size=(size, size), mode="nearest")
        if rgb is not None:
            rgb = F.interpolate(rgb, size=(size, size), mode="bilinear", align_corners=False)
        return rgb, pts

    def _keep(self, key: tuple[int, int], rgb, pts, features) -> None:
        tensors = [t for t in (rgb, pts, *(features or {}).values()) if t is not None]
        size = sum(t.numel() * t.element_size() for t in tensors)
        if self._memory_bytes + size <= self._memory_limit:  # no eviction: draws are uniform, so any kept set serves alike
            self._memory[key] = (rgb, pts, features)
            self._memory_bytes += size

    def __getitem__(self, i: int) -> dict:
        fi, s, e = self.index[i]
        self._file(fi)
        small, data = self._small[fi], self._datasets[fi]
        robot = small["robot_obs"]
        kept = self._memory.get((fi, s))
        if kept is not None and self.cfg.augment == "rescale":  # the rescale below writes new tensors: no copy needed
            rgb, pts, features = kept
        elif kept is not None:  # copies: a caller changing a sample in place must not change the cache
            rgb, pts, features = (None if kept[0] is None else kept[0].clone(), kept[1].clone(),
                                  None if kept[2] is None else {k: v.clone() for k, v in kept[2].items()})
        else:
            rgb, pts, features = self._observation(data, small, s)
            rgb, pts = self._to_model_size(rgb, pts)
            if self._memory_limit:
                self._keep((fi, s), rgb, pts, features)
        if self.cfg.augment == "rescale":  # after the cache, which keeps the frame as observed
            rgb, pts = self._rescale(rgb, pts, np.random.default_rng([self.seed, i, self.augment_round]))
        if "targets" in small and s in small["targets"]:  # stored by preprocess for keypose starts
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
        frames = [s]
        if self.cfg.history > 1:
            before = self.starts[fi][self.starts[fi] < s][-(self.cfg.history - 1):].tolist()
            frames = before + [s]
            frames = [frames[0]] * (self.cfg.history - len(frames)) + frames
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


def read_paraphrases(root: Path, embeddings: dict) -> dict[str, list[str]]:
    """task -> training sentences from ``root/paraphrases.json``, each checked to have every embedding."""
    path = root / "paraphrases.json"
    if not path.exists():
        raise DataError(f"{path}: missing (datasets preprocessed by older versions have none); run el3dd "
                        f"preprocess again with the same --out, which only adds it, or use --instructions recorded")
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
