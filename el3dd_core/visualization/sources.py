"""What ``el3dd visualize`` can open, read into one shape: an ``Episode`` of frames.

Three sources: a preprocessed el3dd episode (``ann_*.h5``), a CALVIN npz split folder (real
CALVIN or a ``collect`` output; ``episode`` picks the annotated segment), and a chain recorded by
``el3dd evaluate --record``. Frames are read lazily; camera geometry comes from the file when
it has it, else from CALVIN's fixed static camera and rigid gripper camera (``calvin_scene.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from el3dd_core import calvin_scene
from el3dd_core.geometry.trajectory import keyposes
from el3dd_core.sim import cameras as C

CAMERAS = ("static", "gripper")


class SourceError(ValueError):
    """Not something el3dd can visualize; the message names the file and the problem."""


@dataclass
class Episode:
    path: Path
    kind: str  # "episode" | "calvin-split" | "eval-chain"
    num_frames: int
    instructions: list[str]  # per frame
    robot_obs: np.ndarray  # (T, 15)
    scene_obs: np.ndarray  # (T, 24)
    keyposes: np.ndarray  # sorted frame indices
    read_frame: object  # t -> {rgb_<cam>, depth_<cam>, K_<cam>, T_<cam>}
    plans: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (frame, (P, 4) world xyz + gripper)
    gripper_open: np.ndarray | None = None  # (T,) 0/1 commanded gripper

    def next_keypose(self, t: int) -> int:
        later = self.keyposes[self.keyposes > t]
        return int(later[0]) if len(later) else self.num_frames - 1

    def trajectory_to_keypose(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """The recorded TCP path from frame t to the next keypose, with the gripper state."""
        k = self.next_keypose(t)
        g = self.gripper_open if self.gripper_open is not None else (self.robot_obs[:, 14] > 0).astype(float)
        return self.robot_obs[t : k + 1, :3], g[t : k + 1]


def _fixed_geometry(cam: str, robot_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = calvin_scene.STATIC_T_WORLD_CAM if cam == "static" else C.gripper_pose(robot_obs)
    return calvin_scene.CAMERAS[cam].intrinsics, T


def _open_h5(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise SourceError(f"{path}: not a readable h5 file ({e})") from None


def _from_episode_h5(path: Path, h) -> Episode:
    need = ["robot_obs", "scene_obs", "keyposes"] + [f"{k}_{c}" for c in CAMERAS for k in ("rgb", "depth", "intrinsics", "T_world_cam")]
    missing = [k for k in need if k not in h]
    if missing:
        raise SourceError(f"{path}: el3dd episode lacks {', '.join(missing)}")
    robot = h["robot_obs"][:]

    def read(t: int) -> dict:
        out = {}
        for c in CAMERAS:
            out[f"rgb_{c}"], out[f"depth_{c}"] = h[f"rgb_{c}"][t], h[f"depth_{c}"][t]
            out[f"K_{c}"], out[f"T_{c}"] = h[f"intrinsics_{c}"][t], h[f"T_world_cam_{c}"][t]
        return out

    n = len(robot)
    grip = (h["actions"][:, 6] > 0).astype(float) if "actions" in h else None
    return Episode(path, "episode", n, [str(h.attrs.get("instruction", ""))] * n, robot, h["scene_obs"][:],
                   h["keyposes"][:].astype(np.int64), read, gripper_open=grip)


def _from_eval_chain(path: Path, h) -> Episode:
    robot, subtask = h["robot_obs"][:], h["subtask"][:]
    sentences = [str(s) for s in h.attrs["instructions"]]
    instr = [sentences[k] if k >= 0 else "(reset)" for k in subtask]

    def read(t: int) -> dict:
        out = {}
        for c in CAMERAS:
            out[f"rgb_{c}"], out[f"depth_{c}"] = h[f"rgb_{c}"][t], h[f"depth_{c}"][t]
            if f"T_world_cam_{c}" in h:
                out[f"K_{c}"], out[f"T_{c}"] = h[f"intrinsics_{c}"][t], h[f"T_world_cam_{c}"][t]
            else:
                out[f"K_{c}"], out[f"T_{c}"] = _fixed_geometry(c, robot[t])
        return out

    plans = list(zip(h["plan_frames"][:].tolist(), h["plans"][:])) if "plans" in h else []
    # Subtask boundaries are the natural keyposes of a chain.
    bounds = np.nonzero(np.diff(subtask) != 0)[0]
    kp = np.unique(np.concatenate([bounds, [len(robot) - 1]])).astype(np.int64)
    return Episode(path, "eval-chain", len(robot), instr, robot, h["scene_obs"][:], kp, read, plans)


def _from_calvin_split(path: Path, episode: int) -> Episode:
    from el3dd_core.data.calvin_split import DataError, read_frame, read_segments

    try:
        segments = read_segments(path)
    except DataError as e:
        raise SourceError(str(e)) from None
    if not 0 <= episode < len(segments):
        raise SourceError(f"{path}: --episode {episode} is outside 0..{len(segments) - 1} (annotated segments)")
    seg = segments[episode]
    try:
        frames = [read_frame(path, f) for f in range(seg.start, seg.end + 1)]
    except DataError as e:
        raise SourceError(str(e)) from None
    robot = np.stack([f["robot_obs"] for f in frames]).astype(np.float64)
    grip = np.array([float(f["actions"][6] > 0) for f in frames])

    def read(t: int) -> dict:
        out = {}
        for c in CAMERAS:
            out[f"rgb_{c}"], out[f"depth_{c}"] = frames[t][f"rgb_{c}"], frames[t][f"depth_{c}"]
            out[f"K_{c}"], out[f"T_{c}"] = _fixed_geometry(c, robot[t])
        return out

    n = len(frames)
    return Episode(path, "calvin-split", n, [seg.instruction] * n, robot,
                   np.stack([f["scene_obs"] for f in frames]), keyposes(robot[:, :3], grip), read, gripper_open=grip)


def open_episode(path: str | Path, episode: int | None = None) -> Episode:
    """An el3dd episode h5, a recorded evaluation chain h5, or a CALVIN split folder (+ ``episode``)."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir():
        from el3dd_core.data.calvin_split import resolve_split

        try:
            split = resolve_split(path, "training")
        except Exception:
            raise SourceError(f"{path}: not a CALVIN split folder (no lang_annotations/auto_lang_ann.npy)") from None
        return _from_calvin_split(split, 0 if episode is None else episode)
    if episode is not None:
        raise SourceError(f"{path}: --episode selects a segment of a CALVIN split folder, not of an h5 file")
    h = _open_h5(path)
    if h.attrs.get("format") == "el3dd-eval-chain":
        return _from_eval_chain(path, h)
    if "schema_version" in h.attrs:
        return _from_episode_h5(path, h)
    raise SourceError(f"{path}: not an el3dd episode or recorded evaluation chain (no schema_version/format attribute)")
