"""Frozen image backbones and the camera-image pipeline shared by training and the feature cache.

``ClipResNetTrunk``: open_clip's CLIP ResNet visual trunk (3DDA uses RN50), returning the stage
outputs res1..res5 (act3 before the average pool, then layer1..layer4; strides 2/4/8/16/32).
Weights: ``"openai"`` through open_clip (online), a local checkpoint file, or ``None`` (random).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from el3dd_core.encoders.text import EncoderError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def prepare_rgb(rgb: np.ndarray | torch.Tensor, resize: int, crop: tuple[int, int]) -> torch.Tensor:
    """uint8 (H, W, 3) -> float (3, h, w) in [0, 1]: resized to ``resize`` (bilinear), then cropped."""
    x = torch.as_tensor(rgb).permute(2, 0, 1).float().div_(255.0)[None]
    if x.shape[-1] != resize or x.shape[-2] != resize:
        x = F.interpolate(x, size=(resize, resize), mode="bilinear", align_corners=False)
    lo, hi = crop
    return x[0, :, lo:hi, lo:hi]


class ClipResNetTrunk(torch.nn.Module):
    LEVELS = ("res1", "res2", "res3", "res4", "res5")

    def __init__(self, model_name: str = "RN50", pretrained: str | None = "openai"):
        super().__init__()
        import open_clip

        try:
            model = open_clip.create_model(model_name, pretrained=pretrained)
        except Exception as e:  # noqa: BLE001
            raise EncoderError(f"CLIP image model {model_name!r} with weights {pretrained!r} cannot be loaded "
                               f"({type(e).__name__}: {e})") from None
        if not hasattr(model.visual, "layer4"):
            raise EncoderError(f"{model_name!r} is not a CLIP ResNet (its visual tower has no layer4)")
        # CLIP's attention pool turns res5 into one embedding; the stage outputs come before it, so it
        # is dropped (14.7 M parameters for RN50 that no forward reads and no checkpoint should carry).
        model.visual.attnpool = torch.nn.Identity()
        self.visual = model.visual.eval()
        for p in self.visual.parameters():
            p.requires_grad_(False)
        self.model_name, self.pretrained = model_name, pretrained
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        v = self.visual
        self.channels = {"res1": v.conv3.out_channels, "res2": v.layer1[-1].conv3.out_channels,
                         "res3": v.layer2[-1].conv3.out_channels, "res4": v.layer3[-1].conv3.out_channels,
                         "res5": v.layer4[-1].conv3.out_channels}

    @property
    def backbone_id(self) -> str:
        weights = "random" if self.pretrained is None else Path(str(self.pretrained)).name
        return f"clip-{self.model_name}-{weights}"

    def train(self, mode: bool = True):  # frozen: BatchNorm stays in eval mode
        return super().train(False)

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, levels: tuple[str, ...] = LEVELS) -> dict[str, torch.Tensor]:
        """rgb (B, 3, H, W) in [0, 1] -> {level: (B, C, H/s, W/s)}."""
        v = self.visual
        x = (rgb - self.mean) / self.std
        x = v.act1(v.bn1(v.conv1(x)))
        x = v.act2(v.bn2(v.conv2(x)))
        res1 = v.act3(v.bn3(v.conv3(x)))
        out = {"res1": res1}
        x = v.layer1(v.avgpool(res1))
        out["res2"] = x
        for name, layer in (("res3", v.layer2), ("res4", v.layer3), ("res5", v.layer4)):
            x = layer(x)
            out[name] = x
        return {k: out[k] for k in levels}
