"""Reading preprocessed h5 episodes: a bounded pool of open files, their small arrays, and a RAM
cache of finished observations.

Memory and file descriptors stay bounded. Frames are read on demand, each DataLoader worker opening
its own handles; the small per-file arrays (robot states, actions, stored targets, camera parameters:
a few kB per file) are read once and kept; finished observations are kept up to a byte budget.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import torch


class EpisodeReader:
    """The h5 files ``files`` under ``root``, read for the cameras ``cameras``.

    feature_cache: a backbone id under ``root/features/``: each episode's cached features are opened
    beside it (``features``). num_poses: stored targets are kept only when preprocess wrote them for
    this many poses (others are computed per sample). memory_cache_gb: the budget of ``keep``.
    """

    # Open h5 files kept at once when not all of them can be. Closing a file costs in proportion to
    # the files open (HDF5: ~2 ms with 64 open, ~18 ms with 512), so there are two regimes: every
    # file stays open when the descriptor limit allows it (no close ever), else a small pool.
    # Handles are opened without a chunk cache: every chunk is one frame, read once per sample.
    SMALL_POOL = 64

    def __init__(self, root: str | os.PathLike, files: list[str], cameras: tuple[str, ...], num_poses: int,
                 feature_cache: str | None = None, memory_cache_gb: float = 0.0):
        self.root, self.files, self.cameras = Path(root), list(files), tuple(cameras)
        self.num_poses, self.feature_cache = num_poses, feature_cache
        self._handles: dict[int, h5py.File] = {}  # open files, least recently used first
        self._datasets: dict[int, dict] = {}  # their image/depth datasets (and feature-cache file)
        self._small: dict[int, dict] = {}  # per-file vectors and camera parameters, kept
        self._pid = None
        #: most files open at once; when more are needed the least recently used is closed
        self.max_open = self._pool_size()
        # (file, frame) -> (rgb or None, points, features or None); keyed by frame, not sample, so
        # that a frame several samples share is kept once
        self._memory: dict[tuple[int, int], tuple] = {}
        self._memory_bytes = 0
        self._memory_limit = int(memory_cache_gb * 2**30)

    def _pool_size(self) -> int:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        per_file = 2 if self.feature_cache else 1
        fits = soft == resource.RLIM_INFINITY or len(self.files) * per_file <= soft // 2
        return max(len(self.files), 1) if fits else self.SMALL_POOL

    # -- the pool of open files ---------------------------------------------------------------

    def file(self, fi: int) -> h5py.File:
        """The open handle of file ``fi``, opened (closing the least recently used file when
        ``max_open`` are open) if it is not; it becomes the most recently used. Its small arrays are
        read on its first opening (``small``)."""
        if self._pid != os.getpid():  # a DataLoader worker: never share h5 handles across processes
            self._handles, self._datasets, self._pid = {}, {}, os.getpid()
        h = self._handles.get(fi)
        if h is not None:
            self._handles[fi] = self._handles.pop(fi)  # most recently used last
            return h
        if len(self._handles) >= self.max_open:  # bound file descriptors: close the least recently used
            self.close(next(iter(self._handles)))
        h = self._handles[fi] = h5py.File(self.root / self.files[fi], "r", rdcc_nbytes=0)
        handles = {}
        for cam in self.cameras:
            handles[f"rgb_{cam}"], handles[f"depth_{cam}"] = h[f"rgb_{cam}"], h[f"depth_{cam}"]
        if self.feature_cache:
            from el3dd_core.data.feature_cache import cache_path

            handles["cache"] = h5py.File(cache_path(self.root, self.feature_cache, self.files[fi]), "r", rdcc_nbytes=0)
        self._datasets[fi] = handles
        if fi not in self._small:
            self._small[fi] = self._read_small(h, handles)
        return h

    def close(self, fi: int) -> None:
        """Close the open file ``fi`` (and its feature-cache file) by its id. ``h5py.File.close()``
        would first look up the file's open objects; we hold none but the dataset handles dropped
        here, so the lookup is skipped. (The close itself still costs in proportion to the files
        open: hence the two regimes of ``max_open``.)"""
        data = self._datasets.pop(fi, {})
        cache = data.pop("cache", None)
        data.clear()
        self._handles.pop(fi).id.close()
        if cache is not None:
            cache.id.close()

    def close_all(self) -> None:
        """Close every open file."""
        for fi in list(self._handles):
            self.close(fi)

    @property
    def open_files(self) -> tuple[int, ...]:
        """Ids of the files open now, least recently used first."""
        return tuple(self._handles)

    @property
    def open_count(self) -> int:
        """How many files are open now (at most ``max_open``)."""
        return len(self._handles)

    # -- what is read from an open file -------------------------------------------------------

    def datasets(self, fi: int) -> dict:
        """The image and depth datasets (``rgb_<cam>``, ``depth_<cam>``) of the open file ``fi``, and
        under ``cache`` its open feature-cache file."""
        return self._datasets[fi]

    def small(self, fi: int) -> dict:
        """File ``fi``'s small arrays: robot_obs, actions, instruction, task, ``K_<cam>`` and
        ``T_<cam>`` (per-frame intrinsics and camera poses, float tensors), the stored targets
        (``targets``: start frame -> row of ``target_arrays``) when they have ``num_poses``, and the
        feature cache's ``cache_rows`` (frame -> row). Opens the file if they were never read."""
        if fi not in self._small:
            self.file(fi)
        return self._small[fi]

    def holds_small(self, fi: int) -> bool:
        """Whether file ``fi``'s small arrays are held (they outlive the file's handle)."""
        return fi in self._small

    def _read_small(self, h: h5py.File, handles: dict) -> dict:
        small = {"robot_obs": h["robot_obs"][:], "actions": h["actions"][:], "instruction": str(h.attrs["instruction"]),
                 "task": str(h.attrs["task"])}
        t = h.get("targets")
        if t is not None and int(t.attrs["num_poses"]) == self.num_poses:  # else recomputed per sample
            small["targets"] = {int(a): j for j, a in enumerate(t["start"][:])}
            small["target_arrays"] = {k: t[k][:] for k in ("trajectory", "open", "abs_xyz")}
        for cam in self.cameras:
            small[f"K_{cam}"] = torch.from_numpy(h[f"intrinsics_{cam}"][:]).float()
            small[f"T_{cam}"] = torch.from_numpy(h[f"T_world_cam_{cam}"][:]).float()
        if "cache" in handles:
            small["cache_rows"] = {int(t): j for j, t in enumerate(handles["cache"]["frames"][:])}
        return small

    def features(self, fi: int, t: int) -> dict[str, torch.Tensor]:
        """The cached features of frame ``t`` of the open file ``fi``: level -> (n_cameras, C, h, w)."""
        c, row = self._datasets[fi]["cache"], self._small[fi]["cache_rows"][t]
        return {lv: torch.stack([torch.from_numpy(c[f"{cam}/{lv}"][row]).float() for cam in self.cameras])
                for lv in c.attrs["levels"]}

    # -- the memory cache ---------------------------------------------------------------------

    @property
    def caching(self) -> bool:
        """Whether the memory cache has a budget (``memory_cache_gb`` > 0)."""
        return bool(self._memory_limit)

    def kept(self, fi: int, t: int) -> tuple | None:
        """The kept (rgb or None, points, features or None) of frame ``t`` of file ``fi``, or None.
        The tensors are the cache's own: a caller that changes them must copy them first."""
        return self._memory.get((fi, t))

    def keep(self, fi: int, t: int, rgb, pts, features) -> None:
        """Keep frame ``t`` of file ``fi`` if it fits in the budget. Nothing is ever evicted: draws are
        uniform, so any kept set serves alike."""
        tensors = [x for x in (rgb, pts, *(features or {}).values()) if x is not None]
        size = sum(x.numel() * x.element_size() for x in tensors)
        if self._memory_bytes + size <= self._memory_limit:
            self._memory[(fi, t)] = (rgb, pts, features)
            self._memory_bytes += size

    def cached(self) -> tuple[int, int]:
        """(frames, bytes) held by the memory cache."""
        return len(self._memory), self._memory_bytes
