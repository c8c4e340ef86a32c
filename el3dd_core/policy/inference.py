"""``Policy``: a trained checkpoint + its processor, from a CALVIN/desk observation and a sentence to poses.

``predict(observation, instruction)`` takes calvin_env's (or the desk's) observation dict: images
and depth of the trained cameras, ``robot_obs``, and optionally ``cameras`` (intrinsics and
T_world_cam; without it CALVIN's fixed static camera and rigid gripper camera are used). It
returns absolute poses: the relative prediction added back onto the current gripper, as 3DDA
executes it. The instruction is embedded once and cached.

``reset(instruction)`` and ``select_action(observation)`` drive a closed loop, one env step at a
time: the policy plans, executes the plan's poses one per step (paced by ``plan_pace``, re-planning
after ``replan_every`` of them) and keeps the poses it planned from for a policy that reads a pose
history. ``el3dd evaluate`` runs its policies through these two methods
(``el3dd_core.evaluation.agents.PolicyAgent``), so a user's loop executes a plan exactly as the
evaluation does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from el3dd_core.data.dataset import lift_depth
from el3dd_core.devices import resolve_device, to_device
from el3dd_core.encoders.image import prepare_rgb
from el3dd_core.geometry.rotations import euler_to_matrix, matrix_to_intrinsic_xyz, matrix_to_quat, sixd_to_matrix
from el3dd_core.geometry.trajectory import gripper_state, plan_euler
from el3dd_core.policy.folders import policy_folder
from el3dd_core.policy.modeling import DiffuserActor
from el3dd_core.policy.pacing import check_plan_pace, paced_indices
from el3dd_core.sim import cameras as C


INFERENCE_MODES = ("eager", "compiled")


def resolve_plan_pace(plan_pace: float | str | None, cfg) -> float | None:
    """``plan_pace`` as metres per step or None: "policy" reads the policy config's own (``cfg.plan_pace``)."""
    return cfg.plan_pace if check_plan_pace(plan_pace) == "policy" else plan_pace


class Policy:
    """``inference``: "eager", or "compiled" (the denoiser's forward through ``torch.compile``: the
    first prediction compiles, about 30 s on 2 cores; then each step runs 1.25-1.4x faster on CPU,
    matching eager to ~1e-6; benchmarks.md). Worth it for long evaluations, not for one plan.

    ``device``: where the model runs (``el3dd_core.devices``; None keeps the model where it is). The
    observation is processed on the CPU and moved; the noise is drawn on the CPU generator given.

    How ``select_action`` executes plans (``el3dd evaluate``'s options of the same names):
    ``inference_steps``: denoising steps per plan (None: the policy's own). ``candidates``: plans
    sampled per planning step, the medoid executed. ``sampler``: None (the policy's own scheduler),
    "ddpm", "ddim" or "ddim-zero". ``replan_every``: poses of a plan executed before planning again
    (None: all of them). ``plan_pace``: metres per env step at which a plan's poses are executed
    ("policy": the policy's own, ``PolicyConfig.plan_pace``; None: one pose per step, as 3DDA;
    ``el3dd_core.policy.pacing.paced_indices``)."""

    def __init__(self, model: DiffuserActor, processor: dict, text_encoder=None, inference: str = "eager",
                 device: str | None = None, *, inference_steps: int | None = None, candidates: int = 1,
                 sampler: str | None = None, replan_every: int | None = None,
                 plan_pace: float | str | None = "policy", path: str | Path | None = None):
        from el3dd_core.diffusion.scheduler import SAMPLERS

        if inference not in INFERENCE_MODES:
            raise ValueError(f"inference must be one of {', '.join(INFERENCE_MODES)}, got {inference!r}")
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        if sampler is not None and sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, got {sampler!r}")
        if sampler == "ddim-zero" and candidates > 1:
            raise ValueError("sampler ddim-zero draws one deterministic plan per observation: candidates must be 1")
        horizon = model.cfg.num_poses
        if replan_every is not None and not 1 <= replan_every <= horizon:
            raise ValueError(f"replan_every must be in 1..{horizon} (the policy plans {horizon} poses)")
        plan_pace = resolve_plan_pace(plan_pace, model.cfg)
        self.model = (model if device is None else model.to(resolve_device(device))).eval()
        if inference == "compiled":
            self.model.denoiser.forward = torch.compile(self.model.denoiser.forward, dynamic=False)
        self.inference = inference
        self.processor = processor
        self.path = None if path is None else Path(path)
        self.inference_steps, self.candidates, self.sampler = inference_steps, candidates, sampler
        self.replan_every, self.plan_pace = replan_every or horizon, plan_pace
        self._encoder = text_encoder
        self._sbert = None
        self._text_cache: dict[str, tuple] = {}
        self.plans = 0  # plans made since loading
        self.last_plan: np.ndarray | None = None  # the latest plan's world xyz and gripper, (P, 4)
        self.instruction: str | None = None
        self.generator: torch.Generator | None = None
        self.history: list[np.ndarray] = []
        self.pending: list[tuple] = []

    @classmethod
    def from_pretrained(cls, path: str | Path, text_encoder=None, inference: str = "eager", device: str = "cpu",
                        *, inference_steps: int | None = None, candidates: int = 1, sampler: str | None = None,
                        replan_every: int | None = None, plan_pace: float | str | None = "policy") -> "Policy":
        """``path``: a policy folder, or a ``train-ldm`` run folder: its EMA weights (``final_ema``) when
        the run trained with them, else ``final`` (``el3dd_core.policy.folders.policy_folder``)."""
        path = policy_folder(path)
        return cls(DiffuserActor.from_pretrained(path), json.loads((path / "processor.json").read_text()), text_encoder,
                   inference, device, inference_steps=inference_steps, candidates=candidates, sampler=sampler,
                   replan_every=replan_every, plan_pace=plan_pace, path=path)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.processor["cameras"])

    @property
    def image_shapes(self) -> dict[str, tuple[int, int]]:
        """(height, width) of each trained camera's images (a processor without ``camera_shapes``: the desk's)."""
        shapes = {c: (C.CAMERAS[c].height, C.CAMERAS[c].width) for c in self.cameras if c in C.CAMERAS}
        shapes.update({c: s for c, s in self.processor.get("camera_shapes", {}).items() if c in self.cameras})
        return {c: tuple(s) for c, s in shapes.items()}

    # ----------------------------------------------------------------- closed loop
    def reset(self, instruction: str, seed=None) -> None:
        """Start a new instruction (CALVIN resets its policy for every subtask of a chain): drop the plan
        under way and the pose history. ``seed`` (an int or a tuple of ints; None: fresh entropy) seeds
        the sampling noise of this instruction's plans."""
        self.instruction = instruction
        self.generator = torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
        self.pending = []
        self.history = []  # robot_obs at this instruction's earlier plans (a policy with history > 1)

    def select_action(self, observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> this env step's absolute action ``(xyz (3,), euler (3,), gripper (1,) in {-1, 1})``, as
        calvin_env's ``env.step`` and the desk's take it.

        ``observation``: the observation dict calvin_env's and the desk's ``reset``/``step`` return, or a
        function of a tuple of camera names that returns one with those cameras rendered (called only
        when the policy plans: ``el3dd evaluate`` renders no image between plans). Between plans the
        observation is not read."""
        if self.instruction is None:
            raise RuntimeError("call reset(instruction) before select_action")
        if not self.pending:
            obs = observation(self.cameras) if callable(observation) else observation
            self._check_images(obs)
            out = self.predict(obs, self.instruction, self.generator, self.inference_steps,
                               candidates=self.candidates, sampler=self.sampler, history=self.history)
            robot_obs = np.asarray(obs["robot_obs"], dtype=np.float64)
            self.history = (self.history + [robot_obs])[-max(1, self.model.cfg.history - 1):]
            self.plans += 1
            self.last_plan = np.concatenate([out["xyz"], out["gripper"][:, None]], axis=1)
            n = self.replan_every
            keep = paced_indices(robot_obs[:6], out["xyz"][:n], out["euler"][:n], self.plan_pace)
            self.pending = [(out["xyz"][i].copy(), out["euler"][i].copy(), out["gripper"][i : i + 1].copy()) for i in keep]
        return self.pending.pop(0)

    def _check_images(self, obs: dict) -> None:
        where = self.path if self.path is not None else "this policy"
        for cam, shape in self.image_shapes.items():
            try:
                got = tuple(np.asarray(obs["rgb_obs"][f"rgb_{cam}"]).shape[:2])
            except KeyError:
                raise ValueError(f"{where}: the observation lacks the {cam} camera this policy was trained on") from None
            if got != shape:
                raise ValueError(f"{where}: trained on {cam} images of {shape[0]}x{shape[1]}, "
                                 f"the simulator renders {got[0]}x{got[1]}")

    def _text(self, instruction: str):
        if instruction not in self._text_cache:
            if self._encoder is None:
                from el3dd_core.encoders.text import load_text_encoder

                self._encoder = load_text_encoder(self.processor["text_encoder"])
            if hasattr(self._encoder, "encode_tokens"):
                feats, mask = self._encoder.encode_tokens([instruction])
                entry = (torch.from_numpy(feats), torch.from_numpy(mask))
            else:
                entry = (torch.from_numpy(self._encoder.encode([instruction])), None)
            sbert = None
            if "sbert_encoder" in self.processor:  # the sbert component's pooled sentence vector
                if self._sbert is None:
                    from el3dd_core.encoders.text import load_text_encoder

                    same = self.processor["sbert_encoder"] == self.processor["text_encoder"]
                    self._sbert = self._encoder if same else load_text_encoder(self.processor["sbert_encoder"])
                sbert = torch.from_numpy(self._sbert.encode([instruction]))
            self._text_cache[instruction] = (*entry, sbert)
        return self._text_cache[instruction]

    def _camera_inputs(self, obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        size, crop = int(self.processor["resize"]), tuple(self.processor["crop"])
        robot_obs = np.asarray(obs["robot_obs"], dtype=np.float64)
        rgbs, pcds = [], []
        for cam in self.cameras:
            try:
                rgb, depth = obs["rgb_obs"][f"rgb_{cam}"], obs["depth_obs"][f"depth_{cam}"]
            except KeyError:
                raise ValueError(f"observation lacks the {cam} camera this policy was trained on") from None
            params = obs.get("cameras", {}).get(cam)
            if params is not None:
                K, T = np.asarray(params["intrinsics"]), np.asarray(params["T_world_cam"])
            else:
                K = C.CAMERAS[cam].intrinsics
                T = C.STATIC_T_WORLD_CAM if cam == "static" else C.gripper_pose(robot_obs)
            pts = lift_depth(torch.from_numpy(np.asarray(depth, dtype=np.float32))[None],
                             torch.from_numpy(K).float()[None], torch.from_numpy(T).float()[None])
            if pts.shape[-1] != size:
                pts = F.interpolate(pts, size=(size, size), mode="nearest")
            rgbs.append(prepare_rgb(np.asarray(rgb), size, crop))
            pcds.append(pts[0, :, crop[0] : crop[1], crop[0] : crop[1]])
        return torch.stack(rgbs)[None], torch.stack(pcds)[None]

    def _plan_euler(self, rot_6d: np.ndarray, current_euler: np.ndarray) -> np.ndarray:
        """The plan's absolute Euler angles. A relative plan under 3DDA's convention (``euler_convention``
        "intrinsic-xyz") is read back as 3DDA's evaluation reads it: the difference's angles under
        Rx Ry Rz, added to the current angles (nickgkan/3d_diffuser_actor, ``relative_to_absolute``)."""
        cfg = self.model.cfg
        if cfg.rotation_target == "relative" and cfg.euler_convention == "intrinsic-xyz":
            return current_euler[None] + matrix_to_intrinsic_xyz(sixd_to_matrix(rot_6d))
        return plan_euler(rot_6d, current_euler, cfg.rotation_target)

    @torch.inference_mode()
    def predict(self, observation: dict, instruction: str, generator: torch.Generator | None = None,
                steps: int | None = None, trace: dict | None = None, candidates: int = 1,
                sampler: str | None = None, history: list | None = None) -> dict[str, np.ndarray]:
        """-> xyz (P, 3), euler (P, 3), quat_xyzw (P, 4), gripper (P,) in {-1, 1}: absolute poses.

        ``history``: the ``robot_obs`` of earlier plans of this subtask, oldest first, for a policy that
        reads past poses (``history`` > 1 in its config). As 3DDA's evaluation does, a subtask starts
        with the current pose repeated, and each plan shifts in the pose it was made from.
        With ``action_bounds`` in the processor (a CALVIN ``statistics.yaml``'s ``act_min_bound`` and
        ``act_max_bound``), planned positions are clipped to them, as 3DDA's evaluation clips.

        ``candidates``: sample that many plans and return their medoid (``DiffuserActor.sample``).
        ``sampler``: None (the policy's own scheduler), "ddpm", "ddim" or "ddim-zero" (``DiffuserActor.sample``).

        ``trace``: filled with ``denoising`` (one (P, 3) world xyz and (P,) open probability per
        step, noise first) and ``fps_xyz`` (world positions of the scene tokens FPS kept)."""
        robot_obs = np.asarray(observation["robot_obs"], dtype=np.float64)
        rgb, pcd = self._camera_inputs(observation)
        h = self.model.cfg.history
        past = [np.asarray(r, dtype=np.float64) for r in (history or [])][-(h - 1):] if h > 1 else []
        states = past + [robot_obs]
        states = [states[0]] * (h - len(states)) + states  # the oldest pose repeated until there are h
        grip = np.stack([gripper_state(r) for r in states])
        text, mask, sbert = self._text(instruction)
        pcd, rgb, curr, text, mask, sbert = to_device((pcd, rgb, torch.from_numpy(grip)[None], text, mask, sbert),
                                                      self.model.device)
        inputs = self.model.prepare_inputs(pcd, curr, text, mask, rgb, sbert=sbert)
        raw = {} if trace is not None else None
        cpu = torch.device("cpu")
        out = to_device(self.model.sample(inputs, generator, steps, raw, candidates, sampler), cpu)
        raw = to_device(raw, cpu)
        if trace is not None:
            trace["denoising"] = [(xyz[0].double().numpy() + robot_obs[:3], p[0].numpy()) for xyz, p in raw["steps"]]
            trace["fps_xyz"] = raw["fps_xyz"][0].double().numpy() + robot_obs[:3]
        xyz = out["xyz"][0].double().numpy() + robot_obs[:3]
        if "action_bounds" in self.processor:
            xyz = np.clip(xyz, self.processor["action_bounds"]["min"], self.processor["action_bounds"]["max"])
        euler = self._plan_euler(out["rotation_6d"][0].double().numpy(), robot_obs[3:6])
        return {"xyz": xyz, "euler": euler, "quat_xyzw": matrix_to_quat(euler_to_matrix(euler)),
                "gripper": np.where(out["open"][0].numpy() > 0.5, 1.0, -1.0)}
