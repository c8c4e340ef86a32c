"""``--env calvin``: the real CALVIN simulator (calvin_env) behind the same interface as the desk.

calvin_env is a git repository, not a package on the registry; a user installs it with
``pip install --no-deps -e calvin_env`` plus its dependencies (DESIGN §7). The adapter:

* builds the env from a CALVIN split's ``.hydra/merged_config.yaml`` (what CALVIN's own
  evaluation does) or from calvin_env's ``conf/config_data_collection.yaml``, dropping the
  tactile camera (it needs tacto and no policy here uses it);
* steps physics without rendering and renders only the cameras a policy asks for;
* judges success with calvin_env's own task oracle (``conf/tasks/new_playtable_tasks.yaml``),
  so the number is CALVIN's number;
* works around two calvin_env problems: its git-commit lookup fails outside a git clone, and
  after ``close()`` its ``__del__`` disconnects again, which can kill a newer physics client
  that reused the id.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from el3dd_core.evaluation.envs import EnvError
from el3dd_core.tasks.symbolic import CALVIN_SPOTS

INSTALL_HINT = ("calvin_env is not installed: clone https://github.com/mees/calvin_env, then "
                "pip install numpy pybullet scipy hydra-core hydra-colorlog gym opencv-python-headless gitpython "
                "numpy-quaternion && pip install --no-deps -e calvin_env")


def require_calvin_env():
    try:
        import calvin_env  # noqa: F401
        import hydra  # noqa: F401
        import omegaconf  # noqa: F401
    except ImportError as e:
        raise EnvError(f"{INSTALL_HINT} ({e})") from None
    import calvin_env

    return Path(calvin_env.__file__).resolve().parents[1]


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
        return cfg
    from hydra import compose, initialize_config_dir

    conf = root / "conf"
    if not (conf / "config_data_collection.yaml").exists():
        raise EnvError(f"{conf}: calvin_env's conf/ folder is missing (install calvin_env from its git clone, -e)")
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        return compose(config_name="config_data_collection", overrides=["cameras=static_and_gripper"])


class CalvinEvalEnv:
    name = "calvin"
    spots = CALVIN_SPOTS

    def __init__(self, calvin_config: str | None = None):
        root = require_calvin_env()
        import hydra
        from omegaconf import OmegaConf, open_dict

        import calvin_env.envs.play_table_env as pte

        pte.get_git_commit_hash = lambda *_: "unknown"  # fails outside a git clone
        cfg = _load_config(calvin_config, root)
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
        self.env = hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True, use_egl=False)
        tasks_cfg = OmegaConf.load(root / "conf" / "tasks" / "new_playtable_tasks.yaml")
        self.oracle = hydra.utils.instantiate(tasks_cfg)
        self.cameras = tuple(c.name for c in self.env.cameras)
        self._info = None

    def reset(self, robot_obs, scene_obs) -> None:
        self.env.reset(robot_obs=np.asarray(robot_obs), scene_obs=np.asarray(scene_obs))
        self._info = self.env.get_info()

    def step(self, action) -> None:
        if isinstance(action, tuple):  # absolute ((xyz), (euler), (g,)); calvin_env wants the gripper as a number
            action = (np.asarray(action[0]), np.asarray(action[1]), np.asarray(action[2]).reshape(-1)[:1])
        e = self.env
        e.robot.apply_action(action)
        for _ in range(e.action_repeat):
            e.p.stepSimulation(physicsClientId=e.cid)
        e.scene.step()
        self._info = e.get_info()

    def observe(self, cameras: tuple[str, ...] = ()) -> dict:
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

    def completed(self, start, task: str) -> bool:
        return task in self.oracle.get_task_info_for_set(start, self._info, {task})

    def close(self) -> None:
        if getattr(self, "env", None) is not None:
            self.env.close()
            self.env.ownsPhysicsClient = False  # its __del__ would disconnect the id again
            self.env = None
