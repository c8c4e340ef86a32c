"""Typed policy configuration with presets (``3dda-calvin``: the reference sizes; ``desk-cpu``: small).

``desk-cpu`` uses the ``patch`` backbone (older versions of the preset used ``cnn``: ``--set policy.backbone=cnn``
reproduces their desk runs); docs/policy.md says why.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from el3dd_core.diffusion.scheduler import SchedulerConfig
from el3dd_core.calvin_scene import CALVIN_REL_BOUNDS
from el3dd_core.geometry.bounds import DESK_REL_BOUNDS
from el3dd_core.geometry.trajectory import ROTATION_TARGETS

BACKBONES = ("clip_rn50", "lseg", "cnn", "patch")
FPS_UPDATES = ("per-step", "per-observation")
PROPRIOS = ("position", "pose", "pose-width")
PATCH_INPUTS = ("rgb", "rgb-xyz")
LAYOUTS = ("3dda", "compact")
EULER_CONVENTIONS = ("extrinsic-xyz", "intrinsic-xyz")


@dataclass
class PolicyConfig:
    """Sizes and choices of the policy. Every field is saved in ``config.json`` beside the weights.

    backbone: "clip_rn50" (frozen CLIP ResNet trunk + trainable FPN, stride-8 level), "lseg"
        (EL3DD: frozen LSeg per-pixel features average-pooled to the stride-8 grid, then a
        trainable 1x1 projection), "cnn" (a small trainable CNN for training from scratch) or
        "patch" (a trainable linear embedding of each token's patch of pixels plus an MLP, a ViT
        stem: about 1 % of the CNN's cost, for training from scratch on a CPU).
    backbone_model / backbone_weights: open_clip name and weights ("openai", a file, or "random");
        for "lseg" the weights are the LSeg checkpoint file (demo_e200.ckpt) or "random".
    lseg_size: "full" (the released checkpoint's sizes) or "tiny" (tests, laptops).
    image_size: square input side after the crop (160 = CALVIN's 200 cropped to 20:180).
    token_stride: pixels per scene token along each image axis. 8 is 3DDA's stride-8 grid (the
        only choice for the pretrained backbones); the "cnn" and "patch" backbones also offer 4.
        Why: a token's xyz is the point at its patch's centre, and at 96 px a desk block covers
        less than one stride-8 patch of the static camera (about 8 cm of table), so a from-scratch
        policy must read where the block sits inside the patch from the features; stride 4 gives 4x
        the tokens, each with a 4x smaller patch.
    patch_inputs: what the "patch" backbone embeds per token: "rgb" (the patch's raw pixels) or
        "rgb-xyz" (also each pixel's world point relative to the token's own point, in units of 2 cm,
        clipped to +-8 cm: 6 s^2 values). Why: a token's xyz is one point, the patch centre's, and
        with values that hold no position (``value_position`` "none") a policy can only learn where
        a block sits inside a patch from the pixels. For the static camera a pixel offset maps to
        the table the same way in every frame, but the gripper camera turns with the hand, so the
        same pixel offset points another way on the table after a yaw; the world offsets say it
        directly, and also carry the patch's 3D shape (a block's top against the table 5 cm below).
        It costs one wider linear layer (a desk-cpu step about the same time). Measured over the desk
        hour it is worse: 37 % success@1 against 52 % for "rgb" beside it (docs/benchmarks.md, 'Desk
        quality'), so both presets keep "rgb". Configs saved before the field existed load as "rgb".
    fps_factor: scene tokens are subsampled by farthest point sampling to ceil(N / fps_factor).
    position_bounds: (min xyz, max xyz) used to normalise relative positions to [-1, 1].
    rotary_scale: every frequency of the 3D rotary encoding is multiplied by this (3DDA: 1). Why:
        3DDA's frequencies run from 1 rad per normalised unit down to 2e-4, and with CALVIN's bounds
        a unit is about 0.3 m, so the finest one turns by 0.03 rad over a centimetre and only the
        first three or four vary at all across the workspace: relative attention barely tells apart
        points a few centimetres away. A scale s makes the finest frequency s rad per unit.
    sbert_dim: width of the pooled S-BERT vector (0 = no ``sbert`` component).
    sbert_combine: "concat" (the vector broadcast to every text token and concatenated along the
        feature axis, then projected: our reading of the paper) or "token" (projected and appended
        as one extra language token).
    diffusion: "action" (3DDA: denoise poses) or "latent" (EL3DD: denoise trajectory-VAE latents).
    vae: the trajectory VAE's config (a dict) when diffusion is "latent"; its frozen weights are
        stored inside this policy's checkpoint.
    proprio: what the model is told about the gripper. "position" (3DDA: its xyz as the query
        token of the proprio cross-attention; everything is relative to the gripper, so the policy
        is invariant to translating the scene, and rotation and open state must be read from the
        images) or "pose" (also its world pose and open state, 10 values, embedded and added to the
        conditioning signal: on a fixed desk a small from-scratch model learns where the drawer,
        slider and switches are from these far faster than from pixels; not translation invariant)
        or "pose-width" (the pose and the fingers' opening width, ``robot_obs[6]`` over 0.08 m, the
        Franka hand's full opening: 11 values). Why the width: a closed gripper with nothing between
        its fingers (about 1 mm) and one holding a handle or a block edge (30-40 mm) are the same
        "closed" to the open state, so a missed grasp must otherwise be read from the images.
    rotation_target: the frame of the planned rotations. "relative" (3DDA's CALVIN setting: each pose's
        wrapped Euler difference from the gripper's current orientation) or "world" (each pose's own
        orientation; positions stay relative to the gripper either way). Why "world": the desk expert
        holds the hand level, so relative targets teach "keep the current tilt"; a policy whose hand
        tilted during one subtask kept the tilt into the next and closed on a knob's edge
        (docs/benchmarks.md, 'Desk quality'). "yaw-relative": the world's roll and pitch, the yaw relative
        to the gripper's (``geometry.trajectory.rotations_from_relative``): level like "world", without
        the desk's absolute yaw, most of the world targets' rotation variance; the ``desk-cpu``
        preset's frame. A latent policy's VAE must be trained on the same frame.
    latent_scheduler: the objective and noise schedule of latent diffusion; a name from
        ``diffusion.scheduler.NAMED_SCHEDULES`` also sets it (``--set policy.latent_scheduler=NAME``).
        Default ("sample-cosine"): ``squaredcos_cap_v2`` with sample prediction, no clipping. The paper's
        objective is epsilon prediction, ``||eps_theta - eps||^2``: "epsilon-linear" offers it, on a linear
        schedule that ends near pure noise without the division by almost 0 below. Why not the position schedule: 3DDA's ``scaled_linear``
        over 25 steps ends at alpha_bar = 0.83, so training never sees more than 0.41 of noise,
        while sampling starts from pure N(0, I) latents; a latent policy trained that way denoised
        a training-like start to 14 mm but pure noise to 55 mm (worse than staying still, gripper at
        chance). The cosine schedule ends at alpha_bar ~ 4e-6, where epsilon prediction is
        degenerate (the clean latent is recovered by dividing by sqrt(alpha_bar): unclipped samples
        were metres off), so the denoiser predicts the clean latent. Latents have unit variance,
        not a [-1, 1] range, so nothing is clipped. Configs saved before this field existed load
        with the position schedule (unclipped), as they were trained.
    value_position: "none" (3DDA: positions enter attention through the rotary terms on queries and
        keys only) or "relative" (the denoiser's attention over tokens with xyz also returns, per
        head, the attention-weighted mean key position relative to the query: a soft pointer; see
        ``layers.Attention``). Why: with rotary terms alone, what a query reads holds no position,
        so a small model must decode where a block is from the pattern of a few heads' weights,
        while a grasp needs it within about a centimetre. Configs saved before the field existed
        load as "none", as they were trained.
    fps_update: "per-step" (3DDA: the FPS scene tokens join the trajectory tokens in the denoiser's
        self-attention, so every denoising pass, conditioned on its step, updates them too) or
        "per-observation" (the FPS tokens go through the same self-attention and language layers
        once per observation, unconditioned, and the trajectory tokens attend to themselves and to
        those tokens layer by layer). Why: the FPS tokens are most of what the denoiser's
        self-attention carries (72 of the desk latent policy's 76 tokens), so with K noise draws a
        training step, and each of the 25 denoising steps of a prediction, spends most of its time
        updating them again; computed once, they cost a K-th in training and a 25th in inference.
        The trajectory tokens still read a scene that self-attention has put in context; only its
        dependence on the step goes. Configs saved before the field existed load as "per-step".
        The ``desk-cpu`` preset uses "per-observation": with 8 noise draws, two desk hours of two
        training seeds solved 45 % and 44 % of CALVIN's 100 first subtasks against 34 % for
        "per-step" with 4 (docs/benchmarks.md, 'Desk quality'); ``3dda-calvin`` keeps 3DDA's.
    euler_convention: how a relative rotation target (a wrapped difference of CALVIN's Euler
        angles) becomes a rotation, for training targets and for reading plans back:
        "extrinsic-xyz" (pybullet's and CALVIN's own ``R = Rz Ry Rx``, as el3dd's geometry uses
        everywhere) or "intrinsic-xyz" (``R = Rx Ry Rz``: pytorch3d's "XYZ", which 3DDA applies to
        CALVIN's angles; a 3DDA checkpoint's rotations live in this frame). The two agree for small
        differences and part for large ones. Only ``rotation_target`` "relative" turns Euler
        differences into rotations; the other targets are physical orientations, read the same way
        under either convention. Configs saved before the field existed load as "extrinsic-xyz".
    layout: the denoiser's and scene encoder's block structure. "3dda" is 3D Diffuser Actor's, exactly
        (``policy/dda_denoiser.py``; proven against 3DDA's own outputs by ``tests/test_3dda_parity.py``):
        language cross-attention before self-attention, AdaLN on attention queries only, feed-forward
        residuals on the modulated input, 4x-wide vision-language feed-forwards with dropout 0.1,
        position and rotation projections before the heads, packed attention projections with a key
        bias, ``N // fps_factor`` FPS tokens, and ``history`` proprio queries. "compact"
        (``policy/denoiser.py``) is the smaller block structure the desk policies were tuned with:
        language after self-attention with its own feed-forward, AdaLN on keys and values too, no
        key bias, ``ceil(N / fps_factor)`` FPS tokens; it alone offers ``value_position`` "relative"
        and ``fps_update`` "per-observation". Configs saved before the field existed load as
        "compact", as they were trained.
    history: how many gripper poses the proprio queries read (3DDA's ``nhist``; its CALVIN script
        uses 3: the current pose and the two before it). "3dda" layout only.
    plan_pace: metres per env step at which ``Policy.select_action`` (and so ``el3dd evaluate``) executes a
        plan: as many of its poses as its path needs (``policy.pacing.paced_indices``); None executes
        every pose, one per step, as 3DDA. Why a pace: a desk plan's 19 poses span a keypose interval of
        the expert's, which moved at about 0.012 m a step, and one pose per step made the desk policies
        creep (measured on the desk: 23 % -> 49 % success@1 for one policy; docs/benchmarks.md, 'Desk
        quality'). The ``desk-cpu`` preset paces at 0.012; ``3dda-calvin`` keeps 3DDA's one pose per step.
        Configs saved before the field existed load with None, as they were evaluated by default.
    latent_position: where latent tokens sit for the rotary relative attention (they have no
        xyz of their own): "gripper" (the current gripper) or "center" (the middle of
        ``position_bounds``).
    """

    embedding_dim: int = 192
    num_heads: int = 8
    backbone: str = "clip_rn50"
    backbone_model: str = "RN50"
    backbone_weights: str = "openai"
    cnn_width: int = 32
    lseg_size: str = "full"
    image_size: int = 160
    token_stride: int = 8
    patch_inputs: str = "rgb"
    num_cameras: int = 2
    text_dim: int = 512
    text_tokens: int = 16
    num_vl_attn_layers: int = 2
    num_proprio_layers: int = 3
    num_scene_cross_layers: int = 2
    num_self_attn_layers: int = 4
    num_branch_layers: int = 2
    fps_factor: int = 3
    num_poses: int = 19
    rotation_dim: int = 6
    position_bounds: tuple = CALVIN_REL_BOUNDS
    rotary_scale: float = 1.0
    position_scheduler: SchedulerConfig = field(default_factory=lambda: SchedulerConfig(beta_schedule="scaled_linear"))
    rotation_scheduler: SchedulerConfig = field(default_factory=lambda: SchedulerConfig(beta_schedule="squaredcos_cap_v2"))
    inference_steps: int = 25
    sbert_dim: int = 0
    sbert_combine: str = "concat"
    diffusion: str = "action"
    vae: dict | None = None
    latent_scheduler: SchedulerConfig = field(default_factory=lambda: SchedulerConfig(
        beta_schedule="squaredcos_cap_v2", prediction_type="sample", clip_sample_range=None))
    latent_position: str = "gripper"
    value_position: str = "none"
    fps_update: str = "per-step"
    proprio: str = "position"
    rotation_target: str = "relative"
    layout: str = "3dda"
    history: int = 1
    euler_convention: str = "intrinsic-xyz"
    plan_pace: float | None = None

    def __post_init__(self):
        if isinstance(self.position_scheduler, dict):
            self.position_scheduler = SchedulerConfig(**self.position_scheduler)
        if isinstance(self.rotation_scheduler, dict):
            self.rotation_scheduler = SchedulerConfig(**self.rotation_scheduler)
        if isinstance(self.latent_scheduler, dict):
            self.latent_scheduler = SchedulerConfig(**self.latent_scheduler)
        self.position_bounds = tuple(tuple(float(v) for v in b) for b in self.position_bounds)
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {', '.join(map(repr, BACKBONES))}, got {self.backbone!r}")
        if self.lseg_size not in ("full", "tiny"):
            raise ValueError(f"lseg_size must be 'full' or 'tiny', got {self.lseg_size!r}")
        if self.backbone == "lseg" and self.image_size % 32:
            raise ValueError(f"the lseg backbone needs image_size a multiple of 32, got {self.image_size}")
        if self.embedding_dim % self.num_heads:
            raise ValueError(f"embedding_dim {self.embedding_dim} is not divisible by num_heads {self.num_heads}")
        if self.embedding_dim % 6:
            raise ValueError(f"embedding_dim {self.embedding_dim} must be divisible by 6 (3D rotary encoding)")
        if self.token_stride not in (4, 8):
            raise ValueError(f"token_stride must be 4 or 8, got {self.token_stride}")
        if self.token_stride != 8 and self.backbone not in ("cnn", "patch"):
            raise ValueError(f"token_stride {self.token_stride} needs the 'cnn' or 'patch' backbone "
                             f"({self.backbone!r} gives stride-8 tokens)")
        if self.patch_inputs not in PATCH_INPUTS:
            raise ValueError(f"patch_inputs must be one of {', '.join(map(repr, PATCH_INPUTS))}, got {self.patch_inputs!r}")
        if self.patch_inputs != "rgb" and self.backbone != "patch":
            raise ValueError(f"patch_inputs {self.patch_inputs!r} needs the 'patch' backbone, got {self.backbone!r}")
        if self.image_size % 8:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 8 (stride-8 tokens)")
        if self.num_self_attn_layers < 1 or self.fps_factor < 1:
            raise ValueError("num_self_attn_layers and fps_factor must be >= 1")
        if not self.rotary_scale > 0:
            raise ValueError(f"rotary_scale must be > 0, got {self.rotary_scale}")
        lo, hi = self.position_bounds
        if any(a >= b for a, b in zip(lo, hi)):
            raise ValueError(f"position_bounds min must be below max, got {self.position_bounds}")
        if self.sbert_combine not in ("concat", "token"):
            raise ValueError(f"sbert_combine must be 'concat' or 'token', got {self.sbert_combine!r}")
        if self.sbert_dim < 0:
            raise ValueError("sbert_dim must be >= 0")
        if self.diffusion not in ("action", "latent"):
            raise ValueError(f"diffusion must be 'action' or 'latent', got {self.diffusion!r}")
        if (self.diffusion == "latent") != (self.vae is not None):
            raise ValueError("latent diffusion needs the VAE's config (and action diffusion none)")
        if self.latent_position not in ("gripper", "center"):
            raise ValueError(f"latent_position must be 'gripper' or 'center', got {self.latent_position!r}")
        if self.value_position not in ("none", "relative"):
            raise ValueError(f"value_position must be 'none' or 'relative', got {self.value_position!r}")
        if self.fps_update not in FPS_UPDATES:
            raise ValueError(f"fps_update must be one of {', '.join(map(repr, FPS_UPDATES))}, got {self.fps_update!r}")
        if self.proprio not in PROPRIOS:
            raise ValueError(f"proprio must be one of {', '.join(PROPRIOS)}, got {self.proprio!r}")
        if self.rotation_target not in ROTATION_TARGETS:
            raise ValueError(f"rotation_target must be one of {', '.join(ROTATION_TARGETS)}, got {self.rotation_target!r}")
        if self.vae is not None and self.vae.get("rotation_target", "relative") != self.rotation_target:
            raise ValueError(f"the VAE was trained on {self.vae.get('rotation_target', 'relative')} rotations, "
                             f"the policy's rotation_target is {self.rotation_target!r}; train the VAE with the same one")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {self.layout!r}")
        if self.euler_convention not in EULER_CONVENTIONS:
            raise ValueError(f"euler_convention must be one of {', '.join(map(repr, EULER_CONVENTIONS))}, "
                             f"got {self.euler_convention!r}")
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history}")
        if self.plan_pace is not None and not self.plan_pace > 0:
            raise ValueError(f"plan_pace must be a positive distance per step in metres or None, got {self.plan_pace}")
        if self.layout == "3dda":
            if self.value_position != "none" or self.fps_update != "per-step":
                raise ValueError("the '3dda' layout has 3DDA's attention only: value_position 'relative' and "
                                 "fps_update 'per-observation' need layout 'compact'")
        elif self.history != 1:
            raise ValueError(f"history {self.history} needs layout '3dda' (the compact layout reads one gripper pose)")
        if not 1 <= self.inference_steps <= self.position_scheduler.num_train_timesteps:
            raise ValueError("inference_steps must be in 1..num_train_timesteps")
        if self.diffusion == "latent" and not 1 <= self.inference_steps <= self.latent_scheduler.num_train_timesteps:
            raise ValueError("inference_steps must be in 1..latent_scheduler.num_train_timesteps")

    @property
    def tokens_per_camera(self) -> int:
        return (self.image_size // self.token_stride) ** 2

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
        if "layout" not in d:  # saved before the field existed: the compact blocks were all there was
            d = {**d, "layout": "compact"}
        if "euler_convention" not in d:  # saved before the field existed: pybullet's, the only one then
            d = {**d, "euler_convention": "extrinsic-xyz"}
        if d.get("diffusion") == "latent" and "latent_scheduler" not in d:  # saved before the field existed
            pos = d.get("position_scheduler") or asdict(cls().position_scheduler)
            pos = pos if isinstance(pos, dict) else asdict(pos)
            d = {**d, "latent_scheduler": {**pos, "clip_sample_range": None}}
        return cls(**d)

    def differences(self, other: "PolicyConfig") -> list[str]:
        # Through JSON, so that a config read back from config.json (lists) equals the one in memory (tuples).
        a, b = json.loads(json.dumps(self.to_dict())), json.loads(json.dumps(other.to_dict()))
        return [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if a[k] != b[k]]


PRESETS = {
    "3dda-calvin": lambda: PolicyConfig(history=3),  # 3DDA's CALVIN script: num_history 3
    "desk-cpu": lambda: PolicyConfig(
        embedding_dim=96, num_heads=4, backbone="patch", cnn_width=32, image_size=96, text_dim=384, text_tokens=1,
        num_vl_attn_layers=1, num_proprio_layers=1, num_scene_cross_layers=1, num_self_attn_layers=2,
        num_branch_layers=1, fps_factor=4, proprio="pose", rotary_scale=300.0, layout="compact",
        position_bounds=DESK_REL_BOUNDS, euler_convention="extrinsic-xyz",
        fps_update="per-observation",  # the desk's best hour over two training seeds
        # the level hand: better than "relative" at three of four training seeds and on their mean
        rotation_target="yaw-relative",
        plan_pace=0.012,  # the desk expert's pace (see the field)
    ),
}


def preset(name: str) -> PolicyConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]()
