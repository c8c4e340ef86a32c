"""Scene encoder: images -> stride-8 feature tokens lifted to 3D, plus projected language tokens.

CLIP ResNet backbone: frozen trunk, trainable FPN whose stride-8 output (res3, fed top-down by
res4 and res5) gives the tokens. The CNN backbone is a small trainable stride-8 (or stride-4)
network; the patch backbone embeds each patch of raw pixels linearly (a ViT stem) and needs no
convolution stack. Each token's position is the camera's world point cloud bilinearly downsampled
to the token grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.policy.dda_layers import ParallelCrossAttention
from el3dd_core.policy.layers import Block, RotaryPositionEncoding3D


class StrideEightFPN(nn.Module):
    """FPN top-down path over res3..res5; returns the stride-8 level (the only one 3DDA uses)."""

    def __init__(self, channels: dict[str, int], dim: int):
        super().__init__()
        self.lateral = nn.ModuleDict({k: nn.Conv2d(channels[k], dim, 1) for k in ("res3", "res4", "res5")})
        self.out = nn.Conv2d(dim, dim, 3, padding=1)

    def forward(self, feats: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.lateral["res5"](feats["res5"])
        for level in ("res4", "res3"):
            lat = self.lateral[level](feats[level])
            x = lat + F.interpolate(x, size=lat.shape[-2:], mode="nearest")
        return self.out(x)


class SmallCNN(nn.Module):
    """Five 3x3 convolutions (widths w, w, 2w, 2w, 4w) and a 1x1 projection; the last convolution's
    stride (2 or 1) makes the output stride 8 or 4."""

    def __init__(self, width: int, dim: int, token_stride: int = 8):
        super().__init__()
        layers, c = [], 3
        for out, stride in ((width, 2), (width, 1), (2 * width, 2), (2 * width, 1), (4 * width, token_stride // 4)):
            layers += [nn.Conv2d(c, out, 3, stride, 1, bias=False), nn.GroupNorm(8, out), nn.ReLU()]  # the norm cancels a bias
            c = out
        layers.append(nn.Conv2d(c, dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.net(rgb * 2 - 1)


class PatchEmbedding(nn.Module):
    """Each ``stride`` x ``stride`` patch of raw pixels embedded linearly (a ViT stem), then a
    two-layer per-token MLP with a residual.

    Why, for training from scratch on a CPU: the five convolutions of ``SmallCNN`` are about 60 % of a
    desk-cpu training step (their FLOPs run near the matmul peak, so no kernel makes them much
    cheaper), and what the desk tasks need from a token is mostly its colour and where inside the
    patch it sits, which a linear map of the patch's pixels holds; where the token is in 3D comes
    from the point cloud, not from the features. This costs about 1 % of the CNN's FLOPs.

    With ``metres_per_unit`` (``patch_inputs`` "rgb-xyz") the linear map also reads each pixel's point
    relative to the token's point (see ``PolicyConfig.patch_inputs``): world offsets in units of
    ``OFFSET_UNIT`` metres, clipped to +-``OFFSET_CLIP`` units so that a patch straddling the table's
    edge and the floor far below stays in range.
    """

    OFFSET_UNIT = 0.02
    OFFSET_CLIP = 4.0

    def __init__(self, dim: int, stride: int, metres_per_unit: tuple[float, float, float] | None = None):
        super().__init__()
        self.stride = stride
        self.with_xyz = metres_per_unit is not None
        self.proj = nn.Linear((6 if self.with_xyz else 3) * stride * stride, dim)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        if self.with_xyz:
            scale = torch.tensor(metres_per_unit, dtype=torch.float32) / self.OFFSET_UNIT
            self.register_buffer("offset_scale", scale.repeat_interleave(stride * stride)[:, None, None], persistent=False)

    def forward(self, rgb: torch.Tensor, pcd: torch.Tensor | None = None, pos: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, dim, H / stride, W / stride). With xyz: ``pcd`` (B, 3, H, W),
        normalised, and ``pos`` (B, 3, H / stride, W / stride), the tokens' own points."""
        patches = F.pixel_unshuffle(rgb * 2 - 1, self.stride)  # (B, 3 s^2, h, w): pixels rearranged, no arithmetic
        if self.with_xyz:
            if pcd is None or pos is None:
                raise ValueError("patch_inputs 'rgb-xyz' embeds the point cloud: give pcd and the token positions")
            s2 = self.stride * self.stride
            offsets = F.pixel_unshuffle(pcd, self.stride) - pos.repeat_interleave(s2, dim=1)  # channel-major, as the pixels
            offsets = (offsets * self.offset_scale).clamp(-self.OFFSET_CLIP, self.OFFSET_CLIP)
            patches = torch.cat([patches, offsets], 1)
        x = self.proj(patches.permute(0, 2, 3, 1))
        return (x + self.mlp(x)).permute(0, 3, 1, 2)


class SceneEncoder(nn.Module):
    def __init__(self, cfg: PolicyConfig, load_backbone_weights: bool = True):
        super().__init__()
        d = cfg.embedding_dim
        self.cfg = cfg
        if cfg.backbone == "clip_rn50":
            from el3dd_core.encoders.image import ClipResNetTrunk

            weights = cfg.backbone_weights if load_backbone_weights and cfg.backbone_weights != "random" else None
            self.trunk = ClipResNetTrunk(cfg.backbone_model, weights)
            self.fpn = StrideEightFPN(self.trunk.channels, d)
        elif cfg.backbone == "lseg":
            from el3dd_core.encoders.lseg import LSegTrunk

            weights = cfg.backbone_weights if load_backbone_weights and cfg.backbone_weights != "random" else None
            self.trunk = LSegTrunk(weights, cfg.lseg_size)
            self.lseg_proj = nn.Conv2d(self.trunk.channels["lseg"], d, 1)
        elif cfg.backbone == "patch":
            lo, hi = cfg.position_bounds
            half = tuple((b - a) / 2 for a, b in zip(lo, hi)) if cfg.patch_inputs == "rgb-xyz" else None
            self.patch = PatchEmbedding(d, cfg.token_stride, half)
        else:
            self.cnn = SmallCNN(cfg.cnn_width, d, cfg.token_stride)
        concat = cfg.sbert_dim if cfg.sbert_combine == "concat" else 0
        self.text_proj = nn.Linear(cfg.text_dim + concat, d)
        if cfg.sbert_dim and cfg.sbert_combine == "token":
            self.sbert_proj = nn.Linear(cfg.sbert_dim, d)
        if cfg.layout == "3dda":  # 3DDA's vision-language layers: dropout 0.1, a 4x-wide feed-forward
            self.vl_layers = nn.ModuleList(ParallelCrossAttention(d, cfg.num_heads) for _ in range(cfg.num_vl_attn_layers))
        else:
            self.vl_layers = nn.ModuleList(Block(d, cfg.num_heads, conditioned=False) for _ in range(cfg.num_vl_attn_layers))
        self.rotary = RotaryPositionEncoding3D(d, cfg.rotary_scale)

    def image_features(self, rgb: torch.Tensor | None, features: dict | None,
                       pcd: torch.Tensor | None = None, pos: torch.Tensor | None = None) -> torch.Tensor:
        """(B*ncam, D, h, w) from images (B*ncam, 3, H, W) or cached trunk features (and, for the patch
        backbone with xyz, the point cloud (B*ncam, 3, H, W) and the token positions (B*ncam, 3, h, w))."""
        if self.cfg.backbone == "clip_rn50":
            feats = features if features is not None else self.trunk(rgb, ("res3", "res4", "res5"))
            return self.fpn(feats)
        if self.cfg.backbone == "lseg":
            feats = features if features is not None else self.trunk(rgb)
            return self.lseg_proj(feats["lseg"])
        if rgb is None:
            raise ValueError(f"the {self.cfg.backbone} backbone trains from pixels: cached features cannot be used")
        return self.patch(rgb, pcd, pos) if self.cfg.backbone == "patch" else self.cnn(rgb)

    def language(self, text, text_mask=None, sbert=None):
        """Language tokens (B, L', D) and their mask, with the S-BERT vector combined if configured."""
        if not self.cfg.sbert_dim:
            return self.text_proj(text), text_mask
        if sbert is None:
            raise ValueError("this policy has the sbert component: it needs the S-BERT sentence embedding")
        if self.cfg.sbert_combine == "concat":
            return self.text_proj(torch.cat([text, sbert[:, None].expand(-1, text.shape[1], -1)], -1)), text_mask
        lang = torch.cat([self.text_proj(text), self.sbert_proj(sbert)[:, None]], 1)
        if text_mask is not None:
            text_mask = torch.cat([text_mask, text_mask.new_ones(text_mask.shape[0], 1)], 1)
        return lang, text_mask

    def forward(self, rgb, pcd, text, text_mask=None, features=None, sbert=None):
        """rgb/pcd (B, ncam, 3, H, W) (pcd normalised to [-1, 1]); text (B, L, text_dim); sbert (B, S).

        Returns scene tokens (B, N, D), their positions (B, N, 3), language tokens (B, L', D) and
        the language mask.
        """
        b, ncam = pcd.shape[:2]
        flat = None if rgb is None else rgb.flatten(0, 1)
        if features is not None:
            features = {k: v.flatten(0, 1) for k, v in features.items()}
        pcd_flat = pcd.flatten(0, 1)
        if self.cfg.backbone == "patch":  # the grid is known before the features: the stem may read the points
            grid = (pcd.shape[-2] // self.cfg.token_stride, pcd.shape[-1] // self.cfg.token_stride)
            pos = F.interpolate(pcd_flat, size=grid, mode="bilinear", align_corners=False)
            f = self.image_features(flat, features, pcd_flat, pos)
        else:
            f = self.image_features(flat, features)
            pos = F.interpolate(pcd_flat, size=f.shape[-2:], mode="bilinear", align_corners=False)
        h, w = f.shape[-2:]
        tokens = f.reshape(b, ncam, -1, h * w).permute(0, 1, 3, 2).reshape(b, ncam * h * w, -1)
        pos = pos.reshape(b, ncam, 3, h * w).permute(0, 1, 3, 2).reshape(b, ncam * h * w, 3)
        lang, text_mask = self.language(text, text_mask, sbert)
        for layer in self.vl_layers:
            if self.cfg.layout == "3dda":
                tokens = layer(tokens, lang, key_mask=text_mask)
            else:
                tokens = layer(tokens, context=lang, context_mask=text_mask)
        return tokens, pos, lang, text_mask
