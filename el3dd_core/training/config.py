"""``TrainConfig``: the options of a ``train-ldm`` run.

The field defaults are 3DDA's reference training; a named recipe's values (``el3dd_core.recipes``:
``recipe("desk-cpu").train_config()``) are what the command line, the demo and the benchmarks train
with. Its own module so that the training steps (``loop.py``) and the entry point (``train_policy.py``)
both read it without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass

from el3dd_core.data.dataset import INSTRUCTIONS, OBSERVATIONS
from el3dd_core.devices import check_device_name
from el3dd_core.policy.configuration import preset
from el3dd_core.training.checkpoint import DECAY_EXEMPTIONS

COMPILE_MODES = ("eager", "compiled")


@dataclass
class TrainConfig:
    """lr/weight_decay: AdamW's peak learning rate and weight decay.
    preset: the policy preset trained (``policy.configuration.PRESETS``).
    recipe: the recipe these options came from (``el3dd_core.recipes``), recorded in the run; None for
        options put together by hand.
    weight_decay_exempt: "none" (every weight decays) or "biases" (3DDA's rule, ``make_optimizer``).
    augment: "none" or "rescale" (3DDA's joint rescale of RGB and points, x0.75-1.25).
    clip_actions: the policy's processor gets the training data's action bounds, and its planned
        positions are clipped to them at evaluation (3DDA's evaluation clips to CALVIN's).
    lr_schedule: "constant" (3DDA's reference) or "cosine": from ``lr`` down to 0 at step ``steps``.
        Both start with a linear warmup over ``warmup_steps``. The rate is a function of the step
        alone, so a resumed run continues on the same curve. With ``max_minutes`` the cosine still
        runs over ``steps``: choose ``steps`` that fit the budget, or the run stops before the rate has
        decayed.
    ema_decay: 0 disables the exponential moving average of the weights; early steps use a lower
        decay (``ema_decay_at``), so the average does not keep the random initial weights.
    val_every / checkpoint_every: in steps; 0 disables.
    text_embedding: an embedding name of the dataset (``meta.json["embeddings"]``); None = the first
        CLIP one, else the first.
    components: the EL3DD components on top of the baseline: any of "sbert", "lseg".
    sbert_embedding: the S-BERT embedding used by the sbert component; None = the first S-BERT one other
        than ``text_embedding``, else the first S-BERT one.
    vae: a train-vae folder: diffusion then runs in its latent space.
    feature_cache: a backbone id under ``DATA/features/`` (``el3dd preprocess --feature-cache``):
        the frozen trunk's features are read instead of computed. Needs augment "none".
    observations: "keyposes" (3DDA), "frames" or "mixed": which frames are training observations (see
        ``DatasetConfig``); validation always uses keypose observations.
    max_minutes: a wall-clock budget: training stops after the step that crosses it (and writes
        its final policy) even before ``steps``; None = no budget. Steps stay deterministic, so a
        budgeted run equals the first N steps of an unbudgeted one.
    memory_cache_gb: RAM for the training samples' finished images and points (``DatasetConfig``);
        0 = read every draw from disk. It changes the speed only: the batches are the same.
    instructions: "recorded" (3DDA) or "paraphrases": which sentence a training draw carries (see
        ``DatasetConfig``); validation always uses the recorded ones.
    instruction_noise: each training draw's instruction vectors (every text embedding the policy
        reads) get Gaussian noise whose expected norm is this fraction of the vector's own norm;
        0 = none (3DDA). Why: evaluation speaks one held-out sentence per task, and a policy that learnt
        its tasks from ten paraphrases each can plan somewhere else entirely for a sentence a little off
        them (the desk's "grasp the handle and close the drawer": docs/benchmarks.md, 'Desk quality'). The
        noise asks the same plan of every vector near a paraphrase. Drawn from its own stream of
        ``(seed, step)``, so the batches and diffusion noises are those of the same run without it.
    noise_draws: diffusion steps (and noises) per observation and training step, all denoised from
        one pass of the scene encoder (``DiffuserActor.compute_loss`` says why); 1 is 3DDA's recipe.
        A step then costs the encoder once and the denoiser ``noise_draws`` times.
    compile: "eager" or "compiled": the training loss (forward and backward) through ``torch.compile``.
        Why: a desk-cpu step is hundreds of small kernels, and fusing them made a step 1.25-1.35x faster
        on a 2-core CPU (docs/benchmarks.md, 'Desk quality'). The first step compiles: about 4 minutes on a
        2-core CPU with a cold cache, 10-20 s from inductor's on-disk cache; ``max_minutes`` counts it.
        The loss matches eager to float rounding, not bit for bit, so a run resumed in another mode
        continues on weights within rounding of the uninterrupted run's. With dropout (the ``3dda``
        layout's language layers) compiled code draws other masks than eager: equal in distribution.
    device: "auto", "cpu", "cuda" or "cuda:N" (``el3dd_core.devices``): where the model, the batches and
        the optimizer live. The samples are read and the noise drawn on the CPU either way, so a seed
        draws the same batches and noises on every device; a run may resume on another device.
    """

    preset: str = "desk-cpu"
    recipe: str | None = None
    weight_decay_exempt: str = "none"
    clip_actions: bool = False
    steps: int = 1000
    batch_size: int = 8
    lr: float = 3e-4
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    weight_decay: float = 5e-3
    ema_decay: float = 0.0
    checkpoint_every: int = 250
    val_every: int = 250
    val_fraction: float = 0.1
    val_samples: int = 16
    seed: int = 0
    text_embedding: str | None = None
    augment: str = "none"
    components: tuple[str, ...] = ()
    sbert_embedding: str | None = None
    vae: str | None = None
    feature_cache: str | None = None
    max_minutes: float | None = None
    observations: str = "keyposes"
    memory_cache_gb: float = 0.0
    instructions: str = "recorded"
    noise_draws: int = 1
    instruction_noise: float = 0.0
    compile: str = "eager"
    device: str = "auto"

    def __post_init__(self):
        check_device_name(self.device)
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"compile must be one of {', '.join(map(repr, COMPILE_MODES))}, got {self.compile!r}")
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")
        if self.weight_decay_exempt not in DECAY_EXEMPTIONS:
            raise ValueError(f"weight_decay_exempt must be one of {', '.join(DECAY_EXEMPTIONS)}, "
                             f"got {self.weight_decay_exempt!r}")
        if not 0 <= self.instruction_noise <= 2:
            raise ValueError(f"instruction_noise must be in [0, 2] (a fraction of the vector's norm), got {self.instruction_noise}")
        if self.instructions not in INSTRUCTIONS:
            raise ValueError(f"instructions must be one of {', '.join(INSTRUCTIONS)}; got {self.instructions!r}")
        if self.memory_cache_gb < 0:
            raise ValueError(f"memory_cache_gb must be >= 0, got {self.memory_cache_gb}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"max_minutes must be positive or None (no budget), got {self.max_minutes}")
        if self.checkpoint_every < 0 or self.val_every < 0:
            raise ValueError("checkpoint_every and val_every must be >= 0 (0 disables)")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"warmup_steps must be in [0, steps), got {self.warmup_steps} with steps {self.steps}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError("ema_decay must be in [0, 1)")
        if not 0 <= self.val_fraction < 1:
            raise ValueError("val_fraction must be in [0, 1)")
        preset(self.preset)  # validates the name
        if self.augment not in ("none", "rescale"):
            raise ValueError(f"augment must be 'none' or 'rescale', got {self.augment!r}")
        if self.observations not in OBSERVATIONS:
            raise ValueError(f"observations must be one of {', '.join(OBSERVATIONS)}; got {self.observations!r}")
        self.components = tuple(self.components)
        bad = [c for c in self.components if c not in ("sbert", "lseg")]
        if bad:
            raise ValueError(f"unknown component(s) {', '.join(bad)}; choose from lseg, sbert (or none)")
