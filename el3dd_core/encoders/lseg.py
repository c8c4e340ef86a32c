"""LSeg's image encoder: a ViT with a DPT decoder giving CLIP-aligned 512-d per-pixel features.

Written from LSeg's published architecture (Li et al. 2022, isl-org/lang-seg), with configurable sizes: ``LSegConfig()``
is the released ``demo_e200.ckpt`` (ViT-L/16 at 384, hooks after blocks 5/11/17/23, DPT with
256 features). ``load_lseg_checkpoint`` maps that checkpoint's keys onto this module strictly:
every key is either loaded (shape-checked) or on a short, documented ignore list, and anything
missing or unexpected is an error that lists it.

Weights are never fetched: the user supplies the checkpoint (no LSeg weights exist on the
package registry). A ``.ckpt`` is read with ``torch.load(weights_only=True)``, which refuses to
run code from the file; a ``.safetensors`` state dict works too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from el3dd_core.encoders.text import EncoderError


@dataclass
class LSegConfig:
    """patch/image_size: the ViT's patch and its training resolution (position grid = size / patch).
    width/depth/heads: the ViT. hooks: blocks whose outputs feed the decoder (0-indexed).
    stages: channels of the four reassembled stages. features: decoder width. out_dim: per-pixel
    feature width (CLIP's 512)."""

    patch: int = 16
    image_size: int = 384
    width: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_ratio: int = 4
    hooks: tuple[int, int, int, int] = (5, 11, 17, 23)
    stages: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    features: int = 256
    out_dim: int = 512

    def __post_init__(self):
        self.hooks, self.stages = tuple(self.hooks), tuple(self.stages)
        if self.width % self.heads:
            raise ValueError(f"LSeg width {self.width} is not divisible by heads {self.heads}")
        if len(self.hooks) != 4 or sorted(self.hooks) != list(self.hooks) or self.hooks[-1] >= self.depth:
            raise ValueError(f"LSeg hooks must be 4 increasing block indices below depth {self.depth}, got {self.hooks}")
        if self.image_size % self.patch:
            raise ValueError("LSeg image_size must be a multiple of patch")


LSEG_PRESETS = {
    "full": LSegConfig,
    "tiny": lambda: LSegConfig(width=32, depth=4, heads=2, hooks=(0, 1, 2, 3), stages=(8, 16, 32, 32), features=16, out_dim=32),
}


class ViTBlock(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = nn.Module()
        self.attn.qkv = nn.Linear(d, 3 * d)
        self.attn.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(d, mlp_ratio * d)
        self.mlp.fc2 = nn.Linear(mlp_ratio * d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.attn.qkv(self.norm1(x)).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        x = x + self.attn.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))
        return x + self.mlp.fc2(F.gelu(self.mlp.fc1(self.norm2(x))))


class ViT(nn.Module):
    def __init__(self, cfg: LSegConfig):
        super().__init__()
        self.cfg = cfg
        grid = cfg.image_size // cfg.patch
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + grid * grid, cfg.width) * 0.02)
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, cfg.width, cfg.patch, cfg.patch)
        self.blocks = nn.ModuleList(ViTBlock(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """-> the token sequences (B, 1 + h*w, width) after each hook block (before any final norm)."""
        b, _, H, W = x.shape
        h, w = H // self.cfg.patch, W // self.cfg.patch
        grid = self.cfg.image_size // self.cfg.patch
        pos = self.pos_embed[:, 1:].reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        if (h, w) != (grid, grid):
            pos = F.interpolate(pos, size=(h, w), mode="bilinear", align_corners=False)
        pos = torch.cat([self.pos_embed[:, :1], pos.flatten(2).transpose(1, 2)], 1)
        x = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], 1) + pos
        outs = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in self.cfg.hooks:
                outs.append(x)
        return outs


class Reassemble(nn.Module):
    """Readout (each patch token with the class token -> Linear + GELU), to a grid, 1x1 conv,
    resample to the stage's stride (x4 / x2 up, as is, /2 down)."""

    def __init__(self, width: int, channels: int, stage: int):
        super().__init__()
        self.readout = nn.Linear(2 * width, width)
        self.project = nn.Conv2d(width, channels, 1)
        self.resample = {0: nn.ConvTranspose2d(channels, channels, 4, 4), 1: nn.ConvTranspose2d(channels, channels, 2, 2),
                         2: nn.Identity(), 3: nn.Conv2d(channels, channels, 3, 2, 1)}[stage]

    def forward(self, tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
        patches = tokens[:, 1:]
        x = F.gelu(self.readout(torch.cat([patches, tokens[:, :1].expand_as(patches)], -1)))
        x = x.transpose(1, 2).reshape(x.shape[0], -1, h, w)
        return self.resample(self.project(x))


class ResidualUnit(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.conv1, self.conv2 = nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.bn1, self.bn2 = nn.BatchNorm2d(c), nn.BatchNorm2d(c)

    def forward(self, x):
        return x + self.bn2(self.conv2(F.relu(self.bn1(self.conv1(F.relu(x))))))


class Fusion(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.unit1, self.unit2 = ResidualUnit(c), ResidualUnit(c)
        self.out_conv = nn.Conv2d(c, c, 1)

    def forward(self, x, skip=None):
        if skip is not None:
            x = x + self.unit1(skip)
        x = F.interpolate(self.unit2(x), scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class LSegImageEncoder(nn.Module):
    """rgb (B, 3, H, W) in [0, 1], H and W multiples of 32 -> L2-normalised features (B, out_dim, H/2, W/2)."""

    def __init__(self, cfg: LSegConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LSegConfig()
        self.vit = ViT(cfg)
        self.reassemble = nn.ModuleList(Reassemble(cfg.width, c, i) for i, c in enumerate(cfg.stages))
        self.layer_rn = nn.ModuleList(nn.Conv2d(c, cfg.features, 3, 1, 1, bias=False) for c in cfg.stages)
        self.fusion = nn.ModuleList(Fusion(cfg.features) for _ in range(4))
        self.head = nn.Conv2d(cfg.features, cfg.out_dim, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        H, W = rgb.shape[-2:]
        if H % 32 or W % 32:
            raise ValueError(f"LSeg needs image sides that are multiples of 32, got {H}x{W}")
        hooks = self.vit((rgb - 0.5) / 0.5)  # LSeg normalises with mean 0.5, std 0.5 (not CLIP's)
        h, w = H // self.cfg.patch, W // self.cfg.patch
        layers = [rn(re(t, h, w)) for t, re, rn in zip(hooks, self.reassemble, self.layer_rn)]
        x = self.fusion[3](layers[3])
        for i in (2, 1, 0):
            x = self.fusion[i](x, layers[i])
        return F.normalize(self.head(x), dim=1)


# ----------------------------------------------------------------------------- checkpoint key map
IGNORED = (
    (re.compile(r"^net\.clip_pretrained\."), "LSeg's frozen CLIP ViT-B/32 text/image model: el3dd embeds instructions with its own text encoder"),
    (re.compile(r"^net\.pretrained\.model\.head\."), "the ViT's ImageNet classifier, unused by LSeg"),
    (re.compile(r"^net\.pretrained\.model\.norm\."), "the ViT's final norm: LSeg's hooks read the blocks before it"),
)
_RULES = (
    (r"^net\.pretrained\.model\.", "vit."),
    (r"^net\.pretrained\.act_postprocess(\d)\.0\.project\.0\.", lambda m: f"reassemble.{int(m[1]) - 1}.readout."),
    (r"^net\.pretrained\.act_postprocess(\d)\.3\.", lambda m: f"reassemble.{int(m[1]) - 1}.project."),
    (r"^net\.pretrained\.act_postprocess(\d)\.4\.", lambda m: f"reassemble.{int(m[1]) - 1}.resample."),
    (r"^net\.scratch\.layer(\d)_rn\.", lambda m: f"layer_rn.{int(m[1]) - 1}."),
    (r"^net\.scratch\.refinenet(\d)\.resConfUnit(\d)\.", lambda m: f"fusion.{int(m[1]) - 1}.unit{m[2]}."),
    (r"^net\.scratch\.refinenet(\d)\.out_conv\.", lambda m: f"fusion.{int(m[1]) - 1}.out_conv."),
    (r"^net\.scratch\.head1\.", "head."),
)


def map_key(key: str) -> str | None:
    """Checkpoint key -> this module's key; None for an ignored key; KeyError for an unknown one."""
    if any(p.match(key) for p, _ in IGNORED):
        return None
    for pattern, repl in _RULES:
        m = re.match(pattern, key)
        if m:
            return (repl if isinstance(repl, str) else repl(m)) + key[m.end():]
    raise KeyError(key)


def _read_state(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - an unpickling refusal has several types
        raise EncoderError(f"{path}: cannot be read safely ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                           "save its state_dict as .safetensors in an environment you trust") from None
    state = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(state, dict):
        raise EncoderError(f"{path}: holds no state_dict")
    return state


def load_lseg_checkpoint(path: str | Path, cfg: LSegConfig | None = None) -> LSegImageEncoder:
    """Build the encoder and load LSeg's checkpoint into it, strictly (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise EncoderError(f"{path}: no such LSeg checkpoint (download demo_e200.ckpt from LSeg's release)")
    state = _read_state(path)
    model = LSegImageEncoder(cfg)
    own = model.state_dict()
    mapped, unexpected = {}, []
    for k, v in state.items():
        try:
            target = map_key(k)
        except KeyError:
            unexpected.append(k)
            continue
        if target is not None:
            if target not in own:
                unexpected.append(k)
            else:
                mapped[target] = v
    missing = sorted(set(own) - set(mapped))
    wrong = [f"{k} {tuple(mapped[k].shape)} != {tuple(own[k].shape)}" for k in own if k in mapped and mapped[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        parts = [f"{len(missing)} missing ({', '.join(missing[:5])})" if missing else "",
                 f"{len(unexpected)} unexpected ({', '.join(unexpected[:5])})" if unexpected else "",
                 f"{len(wrong)} of another shape ({', '.join(wrong[:3])})" if wrong else ""]
        raise EncoderError(f"{path}: does not fit LSeg {model.cfg}: " + "; ".join(p for p in parts if p))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in mapped.items()}, strict=True)
    return model.eval()


class LSegTrunk(nn.Module):
    """Frozen LSeg features pooled to the stride-8 token grid: the policy's ``lseg`` backbone.

    Same interface as ``ClipResNetTrunk`` (``trunk(rgb, levels)``, ``channels``, ``backbone_id``),
    so preprocess's feature cache works with it unchanged (level ``"lseg"``)."""

    LEVELS = ("lseg",)

    def __init__(self, checkpoint: str | None = None, size: str = "full"):
        super().__init__()
        if size not in LSEG_PRESETS:
            raise EncoderError(f"unknown LSeg size {size!r}; choose from {', '.join(LSEG_PRESETS)}")
        cfg = LSEG_PRESETS[size]()
        self.encoder = load_lseg_checkpoint(checkpoint, cfg) if checkpoint else LSegImageEncoder(cfg).eval()
        self.encoder.requires_grad_(False)
        self.checkpoint, self.size = checkpoint, size
        self.channels = {"lseg": cfg.out_dim}

    @property
    def backbone_id(self) -> str:
        return f"lseg-{self.size}-{Path(self.checkpoint).stem if self.checkpoint else 'random'}"

    def train(self, mode: bool = True):  # frozen: BatchNorm stays in eval mode
        return super().train(False)

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, levels: tuple[str, ...] = LEVELS) -> dict[str, torch.Tensor]:
        """rgb (B, 3, H, W) -> {"lseg": (B, out_dim, H/8, W/8)}: the H/2 features average-pooled by 4."""
        return {"lseg": F.avg_pool2d(self.encoder(rgb), 4)}
