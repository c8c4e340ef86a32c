"""Named recipes: the one statement of what each preset trains, with which VAE, and how its plans run.

A recipe bundles a policy preset (``policy.configuration.PRESETS``: sizes, blocks, rotation frame and
plan pace), its training options (``TrainConfig``), and its VAE and VAE-training options. ``el3dd
train-ldm``, ``train-vae``, ``demo``, ``benchmarks/desk_quality.py`` and ``examples/ablation.sh`` build
their configs here, and each run saves the recipe's name beside the values it resolved to
(``train_config.json``: ``"recipe"``). Evaluation follows the policy: its config's ``plan_pace``, and
``evaluate RUN`` takes the EMA weights when the run trained with them.

``desk-cpu`` is the best recipe measured on the desk: a 60-minute hour on 2 cores that averaged 74 %
success@1 and avg len 1.62 over four training seeds (docs/benchmarks.md, 'Desk quality', where every
lever tried is listed with its measured effect). ``3dda-calvin`` is 3D Diffuser Actor's CALVIN script
(``scripts/train_trajectory_calvin.sh``: lr 3e-4, weight decay 5e-3, 30 samples on each of 6 GPUs,
600000 iterations, validation every 5000) with its rescale augmentation and bias exemption.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from el3dd_core import overrides as ov

RECIPE_NAMES = ("desk-cpu", "3dda-calvin")

# Policy fields the training sets from the data or the VAE; a --set on them would be overwritten.
DATA_FIELDS = {
    "text_dim": "it is the data's text embedding width", "sbert_dim": "it is the data's S-BERT width",
    "position_bounds": "they are the data's action bounds", "diffusion": "--vae chooses latent diffusion",
    "vae": "--vae gives the VAE", "backbone_weights": "give --backbone-weights",
}


@dataclass(frozen=True)
class Recipe:
    """training / vae_training / vae: ``TrainConfig``, ``VAETrainConfig`` and ``VAEConfig`` fields that
    differ from those dataclasses' defaults (3DDA's reference values). The policy is the preset of the
    same name."""

    name: str
    training: dict[str, Any] = field(default_factory=dict)
    vae_training: dict[str, Any] = field(default_factory=dict)
    vae: dict[str, Any] = field(default_factory=dict)

    def policy_config(self):
        from el3dd_core.policy.configuration import preset

        return preset(self.name)

    def train_config(self, **changes):
        """The recipe's ``TrainConfig``, with ``changes`` (field values) on top."""
        from el3dd_core.training.config import TrainConfig

        return TrainConfig(**{"preset": self.name, "recipe": self.name, **self.training, **changes})

    def vae_train_config(self, **changes):
        from el3dd_core.training.train_vae import VAETrainConfig

        return VAETrainConfig(**{"recipe": self.name, **self.vae_training, **changes})

    def vae_config(self, **changes):
        from el3dd_core.vae.configuration import VAEConfig

        return VAEConfig(**{"rotation_target": self.policy_config().rotation_target, **self.vae, **changes})


RECIPES = {
    "desk-cpu": Recipe(
        "desk-cpu",
        training=dict(
            lr=6e-4,  # twice 3DDA's: an hour is short of steps (1.2e-3 was worse)
            batch_size=16,  # the hour's global batch (two processes of 8 on 2 cores)
            ema_decay=0.9997,  # the averaged weights solved twice the first subtasks of the last ones
            observations="mixed", instructions="paraphrases", noise_draws=8,
            augment="rescale",  # 74 % / 1.62 against 68.5 % / 1.42 without, over four seeds
            steps=1_000_000, max_minutes=60.0,  # an hour: the clock stops it
            val_every=1000, checkpoint_every=500,
            memory_cache_gb=3.0,  # speed only: the batches are the same without it
        ),
        vae_training=dict(steps=4000, observations="mixed"),
    ),
    "3dda-calvin": Recipe(
        "3dda-calvin",
        training=dict(
            lr=3e-4, weight_decay=5e-3, batch_size=180, steps=600_000, val_every=5000, checkpoint_every=5000,
            augment="rescale", weight_decay_exempt="biases", clip_actions=True,
        ),
        vae_training=dict(observations="keyposes"),
    ),
}


def recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose from {', '.join(RECIPES)}")
    return RECIPES[name]


def collect_overrides(sets: list[str] | tuple[str, ...] = (), config_file: str | Path | None = None) -> dict[str, Any]:
    """A config file's overrides, then ``--set``'s on top (the command line wins)."""
    out = ov.read_config_file(config_file) if config_file is not None else {}
    out.update(ov.parse_assignments(list(sets)))
    return out


def train_ldm_configs(name: str, *, vae: str | Path | None = None, components: tuple[str, ...] | str = (),
                      backbone_weights: str | None = None, feature_cache: str | None = None,
                      overrides: dict[str, Any] | None = None, **budget):
    """-> (TrainConfig, PolicyConfig) of ``el3dd train-ldm``: the recipe, the run's inputs, then the
    overrides (training fields by name, policy fields as ``policy.NAME``).

    The rules between them, stated once: latent diffusion is what a ``vae`` gives (the policy's
    ``diffusion`` follows it); the ``lseg`` component is the ``lseg`` backbone and needs its weights (the
    checkpoint, or "random"); ``budget`` (steps, max_minutes, batch_size, seed, device) are plain
    training fields the command line names."""
    r = recipe(name)
    comps = _components(components)
    if "lseg" in comps and backbone_weights is None:
        raise ValueError("the lseg component needs --backbone-weights: LSeg's checkpoint (demo_e200.ckpt) or 'random'")
    groups = ov.split(overrides or {}, ("policy",))
    tcfg = r.train_config(components=comps, vae=None if vae is None else str(vae), feature_cache=feature_cache,
                          **{k: v for k, v in budget.items() if v is not None})
    tcfg = ov.apply(tcfg, groups[""], fixed={"preset": "give --preset", "recipe": "give --preset",
                                             "vae": "give --vae", "components": "give --components",
                                             "feature_cache": "give --feature-cache"})
    pcfg = r.policy_config()
    if "lseg" in comps:
        if "backbone" in groups["policy"]:
            raise ValueError("policy.backbone with the lseg component: the lseg backbone is the lseg component "
                             "(give --components lseg and no policy.backbone)")
        pcfg = dataclasses.replace(pcfg, backbone="lseg")
    elif groups["policy"].get("backbone") == "lseg":
        raise ValueError("policy.backbone=lseg: the lseg backbone is the lseg component (give --components lseg)")
    if backbone_weights is not None:
        pcfg = dataclasses.replace(pcfg, backbone_weights=backbone_weights)
    pcfg = ov.apply(pcfg, groups["policy"], prefix="policy.", fixed=DATA_FIELDS)
    return tcfg, pcfg


def train_vae_configs(name: str, overrides: dict[str, Any] | None = None, **budget):
    """-> (VAETrainConfig, VAEConfig) of ``el3dd train-vae``: the recipe, ``budget`` (steps, batch_size,
    seed, device), then the overrides (training fields by name, VAE fields as ``vae.NAME``)."""
    r = recipe(name)
    groups = ov.split(overrides or {}, ("vae",))
    tcfg = ov.apply(r.vae_train_config(**{k: v for k, v in budget.items() if v is not None}), groups[""])
    vcfg = ov.apply(r.vae_config(), groups["vae"], prefix="vae.",
                    fixed={"position_bounds": "they are the data's action bounds",
                           "scale_factor": "train-vae computes it from the data", "num_poses": "it is the data's"})
    return tcfg, vcfg


def _components(components: tuple[str, ...] | str) -> tuple[str, ...]:
    """``--components``' comma list (or "none") as a tuple; ``TrainConfig`` checks the names."""
    if isinstance(components, str):
        return () if components in ("", "none") else tuple(c.strip() for c in components.split(",") if c.strip())
    return tuple(components)
