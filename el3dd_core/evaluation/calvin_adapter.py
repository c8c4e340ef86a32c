"""``--env calvin``: the real CALVIN simulator (calvin_env) behind the same interface as the desk.

calvin_env is a git repository, not a package on the registry; a user installs it with
``pip install --no-deps -e calvin_env`` plus its dependencies. The adapter:

* builds the env from a CALVIN split's ``.hydra/merged_config.yaml`` (what CALVIN's own
  evaluation does) or from calvin_env's ``conf/config_data_collection.yaml``, dropping the
  tactile camera (it needs tacto and no policy here uses it);
* steps physics without rendering (calvin_env's own reset and step render every camera) and renders
  only the cameras a policy asks for, when it asks;
* judges success with calvin_env's own task oracle (``conf/tasks/new_playtable_tasks.yaml``),
  so the number is CALVIN's number;
* refuses, with one line, an install without its ``conf/`` or ``data/`` folder, a config of another
  scene than D (CALVIN's evaluation scene, whose start states ``CALVIN_SPOTS`` holds), and an oracle
  that does not know one of the 34 tasks (calvin_env's ``Tasks`` would answer "not done" for ever);
* works around three calvin_env problems: its git-commit lookup fails outside a git clone; it puts
  the robot's pedestal into pybullet client 0, not its own (``_add_base_cylinder``); and after
  ``close()`` its ``__del__`` disconnects again, which can kill a newer physics client that reused
  the id.

calvin_env's dependencies talk while it is built (hydra's migration warnings, gym's notice that it is
unmaintained); ``_quietly`` keeps that off the user's terminal, once per worker, and lets errors through.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from pathlib import Path

import numpy as np

from el3dd_core.calvin_scene import CALVIN_SPOTS
from el3dd_core.evaluation.env_base import EnvError

INSTALL_HINT = ("calvin_env is not installed: clone https://github.com/mees/calvin_env, then "
                "pip install numpy pybullet scipy hydra-core hydra-colorlog gym opencv-python-headless gitpython "
                "numpy-quaternion && pip install --no-deps -e calvin_env")


EVAL_SCENE = "D"  # CALVIN evaluates on scene D (task_D_D, task_ABC_D); CALVIN_SPOTS are its start states
TASKS_FILE = Path("conf") / "tasks" / "new_playtable_tasks.yaml"


@contextlib.contextmanager
def _quietly():
    """Building calvin_env without its dependencies' warnings and notices on stderr; an exception still
    propagates, with what they said attached as a note."""
    said = io.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stderr(said):
        warnings.simplefilter("ignore")
        try:
            yield
        except BaseException as e:
            if said.getvalue().strip():
                e.add_note(said.getvalue().strip())
            raise


def require_calvin_env():
    """-> calvin_env's install root (the git clone installed with -e), which holds conf/ and data/."""
    try:
        with _quietly():
            import calvin_env  # noqa: F401
            import gym  # noqa: F401  (calvin_env's envs import it; its notice goes with the rest)
            import hydra  # noqa: F401
            import omegaconf  # noqa: F401
    except ImportError as e:
        raise EnvError(f"{INSTALL_HINT} ({e})") from None
    import calvin_env

    return Path(calvin_env.__file__).resolve().parents[1]


def _check_root(root: Path) -> None:
    for folder, holds in (("conf", "its hydra configs"), ("data", "the scene and robot models")):
        if not (root / folder).is_dir():
            raise EnvError(f"{root / folder}: calvin_env's {folder}/ folder ({holds}) is missing; install calvin_env "
                           "from its git clone with pip install --no-deps -e")
    if not (root / TASKS_FILE).is_file():
        raise EnvError(f"{root / TASKS_FILE}: calvin_env's task oracle config is missing (install calvin_env from its "
                       "git clone with pip install --no-deps -e)")


def _load_tasks(root: Path):
    """calvin_env's oracle config, checked to know every one of the 34 tasks."""
    from omegaconf import OmegaConf

    from el3dd_core.tasks.symbolic import TASK_NAMES

    path = root / TASKS_FILE
    try:
        cfg = OmegaConf.load(path)
        known = set(cfg.tasks)
    except Exception as e:  # yaml and omegaconf errors come in many types
        raise EnvError(f"{path}: not calvin_env's task oracle config ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    missing = [t for t in TASK_NAMES if t not in known]
    if missing:
        raise EnvError(f"{path}: calvin_env's task oracle does not know {len(missing)} of CALVIN's 34 tasks "
                       f"({', '.join(missing)}); install calvin_env from mees/calvin_env")
    return cfg


def scene_of_config(cfg) -> str | None:
    """The CALVIN scene (A, B, C or D) whose table a config builds; None when it names none."""
    import re

    from omegaconf import OmegaConf

    table = OmegaConf.select(cfg, "env.scene_cfg.objects.fixed_objects.table.file", default=None,
                             throw_on_resolution_failure=False)
    m = re.search(r"calvin_table_([A-Z])\b", str(table)) if table is not None else None
    return m.group(1) if m else None


def _check_scene(cfg, where) -> None:
    scene = scene_of_config(cfg)
    if scene != EVAL_SCENE:
        what = f"is a config of scene {scene}" if scene else "names no CALVIN table (env.scene_cfg.objects.fixed_objects.table.file)"
        raise EnvError(f"{where}: {what}; CALVIN's evaluation chains start from scene {EVAL_SCENE}'s states, so give "
                       f"a split of scene {EVAL_SCENE} (task_D_D or task_ABC_D validation) or no --calvin-config")


def check_calvin(calvin_config: str | None = None) -> Path:
    """Everything ``CalvinEvalEnv`` needs, checked without building it (fast, for the parent process):
    calvin_env installed with its conf/ and data/, a config of scene D, an oracle that knows the 34 tasks.
    -> calvin_env's root."""
    root = require_calvin_env()
    _check_root(root)
    with _quietly():
        _load_config(calvin_config, root)
    _load_tasks(root)
    return root


def _load_config(calvin_config: str | None, root: Path):
    from omegaconf import OmegaConf

    if calvin_config is not None:
        p = Path(calvin_config)
        candidates = [p, p / ".hydra" / "merged_config.yaml", p / "validation" / ".hydra" / "merged_config.yaml"]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise EnvError(f"{calvin_config}: no .hydra/merged_config.yaml (give a CALVIN split folder or the yaml)")
        try:
            cfg = OmegaConf.load(found)
        except Exception as e:  # yaml errors come in many types
            raise EnvError(f"{found}: not a readable hydra config ({e})") from None
        if "env" not in cfg or "cameras" not in cfg:
            raise EnvError(f"{found}: has no env/cameras section (not a CALVIN dataset config)")
        _check_scene(cfg, found)
        return cfg
    from hydra import compose, initialize_config_dir

    conf = root / "conf"
    if not (conf / "config_data_collection.yaml").exists():
        raise EnvError(f"{conf}: calvin_env's conf/ folder is missing (install calvin_env from its git clone, -e)")
    try:
        with initialize_config_dir(config_dir=str(conf), version_base=None):
            cfg = compose(config_name="config_data_collection", overrides=["cameras=static_and_gripper"])
    except Exception as e:  # hydra's errors come in many types
        raise EnvError(f"{conf}: calvin_env's config does not compose ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    _check_scene(cfg, conf / "config_data_collection.yaml")
    return cfg


def calvin_action(action):
    """An action as calvin_env's ``step`` takes it: relative 7-vectors pass; an absolute
    ``((xyz), (euler), (g,))`` gets its gripper as a 1-element array (calvin_env wants a number)."""
    if isinstance(action, tuple):
        return np.asarray(action[0]), np.asarray(action[1]), np.asarray(action[2]).reshape(-1)[:1]
    return action


def _add_base_cylinder(robot) -> None:
    """calvin_env's ``Robot.add_base_cylinder`` (the white pedestal under the arm, only seen, never touched),
    created in the robot's own physics client. calvin_env's passes no client, so pybullet puts it in
    client 0: where a process holds one env (CALVIN's evaluation) that is the env's own, but where it holds
    several, the env in client 0 gets every pedestal and the others none, and their images differ."""
    import pybullet as p

    pos = robot.base_position.copy()
    pos[2] /= 2
    angle = p.getEulerFromQuaternion(robot.base_orientation)[2]
    pos[0] -= np.cos(angle) * 0.05
    pos[1] -= np.sin(angle) * 0.05
    cylinder = p.createVisualShape(shapeType=p.GEOM_CYLINDER, rgbaColor=[1, 1, 1, 1], radius=0.13,
                                   length=robot.base_position[2], visualFramePosition=pos, physicsClientId=robot.cid)
    p.createMultiBody(baseVisualShapeIndex=cylinder, physicsClientId=robot.cid)


class CalvinEvalEnv:
    name = "calvin"
    spots = CALVIN_SPOTS

    def __init__(self, calvin_config: str | None = None):
        root = require_calvin_env()
        import hydra
        from omegaconf import open_dict

        with _quietly():
            import calvin_env.envs.play_table_env as pte
            import calvin_env.robot.robot as calvin_robot

        pte.get_git_commit_hash = lambda *_: "unknown"  # fails outside a git clone
        calvin_robot.Robot.add_base_cylinder = _add_base_cylinder  # into the env's own physics client
        _check_root(root)
        with _quietly():
            cfg = _load_config(calvin_config, root)
        tasks_cfg = _load_tasks(root)
        with open_dict(cfg):
            for cam in [c for c in cfg.cameras if c not in ("static", "gripper")]:
                del cfg.cameras[cam]
            if "static" not in cfg.cameras or "gripper" not in cfg.cameras:
                raise EnvError("the CALVIN config lacks the static or gripper camera")
            # A merged_config's data paths point at the machine that recorded it; use the install's.
            cfg.env.scene_cfg.data_path = str(root / "data")
            cfg.env.robot_cfg.data_path = str(root / "data") if "data_path" in cfg.env.robot_cfg else None
            if cfg.env.robot_cfg.data_path is None:
                del cfg.env.robot_cfg.data_path
        with _quietly():
            self.env = hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True, use_egl=False)
            self.oracle = hydra.utils.instantiate(tasks_cfg)
        self.cameras = tuple(c.name for c in self.env.cameras)
        self._info = None
        self._world = None

    # calvin_env's reset() and step() end in get_obs(), which renders every camera (static and gripper:
    # ~64 ms on a CPU against ~1.6 ms of physics a step, docs/benchmarks.md). reset and step below are
    # those methods' physics without it; observe renders what it is asked for. Rendering reads the
    # simulation and changes nothing in it, so what observe returns after any actions equals get_obs()
    # after the same actions (tests/test_calvin_speed.py checks it bit for bit, with the oracle's decisions).

    def reset(self, robot_obs, scene_obs) -> None:
        e = self.env  # PlayTableSimEnv.reset without its get_obs()
        e.scene.reset(np.asarray(scene_obs))
        e.robot.reset(np.asarray(robot_obs))
        e.p.stepSimulation(physicsClientId=e.cid)
        self._info = e.get_info()
        self._world = None
        info = e.robot.get_observation()[1]
        orn = info["tcp_orn"]  # euler where the robot's euler_obs is set (CALVIN's configs), else a quaternion
        self.target_pos = np.array(info["tcp_pos"], dtype=float)
        self.target_euler = np.array(orn if len(orn) == 3 else e.p.getEulerFromQuaternion(orn), dtype=float)
        self.gripper_action = 1.0 if float(np.asarray(robot_obs)[14]) >= 0 else -1.0

    def step(self, action) -> None:
        e = self.env  # PlayTableSimEnv.step (not in VR) without its get_obs()
        action = calvin_action(action)
        e.robot.apply_action(action)
        # The commanded target, which calvin_env keeps only for relative actions (the expert reads it).
        if isinstance(action, tuple):
            self.target_pos, self.target_euler = np.array(action[0], dtype=float), np.array(action[1], dtype=float)
        elif e.robot.use_target_pose:
            self.target_pos, self.target_euler = np.array(e.robot.target_pos), np.array(e.robot.target_orn)
        self.gripper_action = float(e.robot.gripper_action)
        for _ in range(e.action_repeat):
            e.p.stepSimulation(physicsClientId=e.cid)
        e.scene.step()
        self._info = e.get_info()

    def observe(self, cameras: tuple[str, ...] = ()) -> dict:
        """calvin_env's get_obs() with only ``cameras`` rendered (in calvin_env's camera order)."""
        unknown = [c for c in cameras if c not in self.cameras]
        if unknown:
            raise EnvError(f"calvin_env has no camera {', '.join(map(repr, unknown))} (it has {', '.join(self.cameras)})")
        obs = {"rgb_obs": {}, "depth_obs": {}}
        for cam in self.env.cameras:
            if cam.name in cameras:
                rgb, depth = cam.render()
                obs["rgb_obs"][f"rgb_{cam.name}"] = rgb
                obs["depth_obs"][f"depth_{cam.name}"] = depth
        obs.update(self.env.get_state_obs())
        return obs

    def task_state(self):
        return self._info

    def expert_world(self):
        """The scripted expert's privileged view of this env (``evaluation/calvin_world.py``)."""
        from el3dd_core.evaluation.calvin_world import CalvinWorld

        if self._world is None:
            self._world = CalvinWorld(self)
        return self._world

    def completed(self, start, task: str) -> bool:
        if task not in self.oracle.tasks:  # calvin_env's Tasks would answer "not done" for ever
            raise EnvError(f"calvin_env's task oracle does not know the task {task!r}")
        return task in self.oracle.get_task_info_for_set(start, self._info, {task})

    def close(self) -> None:
        if getattr(self, "env", None) is not None:
            self.env.close()
            self.env.ownsPhysicsClient = False  # its __del__ would disconnect the id again
            self.env = None
