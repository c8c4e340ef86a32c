"""Building blocks: 3D rotary position encoding, AdaLN, relative attention, FFN, farthest point sampling."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RotaryPositionEncoding3D(nn.Module):
    """3DDA's rotary encoding: dim/3 channels per axis, frequencies exp(-ln(1e4) 2i / (dim/3)),
    all multiplied by ``scale`` (3DDA: 1).

    Returns (cos, sin), each (B, N, dim), for positions (B, N, 3) normalised to [-1, 1].
    """

    def __init__(self, dim: int, scale: float = 1.0):
        super().__init__()
        self.per_axis = dim // 3
        i = torch.arange(0, self.per_axis, 2, dtype=torch.float32)
        self.register_buffer("freq", scale * torch.exp(-math.log(10000.0) * i / self.per_axis), persistent=False)

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ang = xyz.unsqueeze(-1) * self.freq  # (B, N, 3, per_axis/2)
        ang = ang.repeat_interleave(2, dim=-1).flatten(-2)  # (B, N, dim), each frequency on a pair
        return ang.cos(), ang.sin()


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin)."""
    x2 = torch.stack([-x[..., 1::2], x[..., 0::2]], dim=-1).flatten(-2)
    return x * cos + x2 * sin


class AdaLN(nn.Module):
    """FiLM from a conditioning signal: SiLU -> Linear -> (scale, shift); zero-initialised."""

    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        nn.init.zeros_(self.proj[1].weight)
        nn.init.zeros_(self.proj[1].bias)

    def forward(self, x: torch.Tensor, signal: torch.Tensor | None) -> torch.Tensor:
        if signal is None:
            return x
        scale, shift = self.proj(signal).unsqueeze(1).chunk(2, dim=-1)
        return x * (1 + scale) + shift


# Relative positions read out of the values are in normalised units (about half a metre on the
# desk); this factor makes one unit of the read-out a few centimetres, the scale a grasp needs.
VALUE_POSITION_SCALE = 10.0


class Attention(nn.Module):
    """Multi-head attention through scaled_dot_product_attention, rotary applied before the head split.

    ``value_position=True`` also reads where the attended keys are: each head's values carry the
    keys' xyz, so each head returns its attention-weighted mean key position, from which the query's
    own xyz is subtracted, and the output projection sees that relative position beside the head's
    features. Why: rotary terms act on the attention weights only, so a query can tell *that* it
    attends a block, but the values it reads hold no *where*; a small model then has to decode
    positions from the pattern of a few heads' weights. Here, a head that attends one block's tokens
    reads the block's offset from the query directly (a soft pointer, exact to the tokens' points).
    It is Point Transformer's relative position term in the values, kept linear in the offset, so that
    the sum over keys is one extra 3-vector per head and the attention still runs as one fused call.
    Translation invariant, like the rotary terms.
    """

    def __init__(self, dim: int, heads: int, value_position: bool = False):
        super().__init__()
        self.heads = heads
        self.value_position = value_position
        # No key bias: softmax is invariant to it, so its gradient is pure rounding noise.
        self.q, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.o = nn.Linear(dim + (3 * heads if value_position else 0), dim)
        self.k = nn.Linear(dim, dim, bias=False)
        if value_position:  # the position inputs start at zero weight: at initialisation this is 3DDA's
            with torch.no_grad():  # attention, and a diffuse read-out (the mean of the whole scene, metres
                for h in range(heads):  # away) does not swamp the residual stream before it is useful
                    col = h * (dim // heads + 3) + dim // heads
                    self.o.weight[:, col:col + 3].zero_()

    def project_kv(self, context, k_rot=None, k_pos=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of a context, head-split: computed once when the context is constant.
        With ``value_position`` the values end with the keys' xyz ``k_pos`` (B, N, 3)."""
        k, v = self.k(context), self.v(context)
        if k_rot is not None:
            k = apply_rotary(k, *k_rot)
        b, n, d = k.shape
        h = self.heads
        k, v = k.reshape(b, n, h, d // h).transpose(1, 2), v.reshape(b, n, h, d // h).transpose(1, 2)
        if self.value_position:
            if k_pos is None:
                raise ValueError("this attention reads key positions: it needs the keys' xyz")
            v = torch.cat([v, (k_pos * VALUE_POSITION_SCALE)[:, None].expand(b, h, n, 3)], dim=-1)
        return k, v

    def forward(self, query, key, value, q_rot=None, k_rot=None, key_mask=None, kv=None, q_pos=None, k_pos=None):
        q = self.q(query)
        if q_rot is not None:
            q = apply_rotary(q, *q_rot)
        b, nq, d = q.shape
        h = self.heads
        k, v = kv if kv is not None else self.project_kv(key, k_rot, k_pos)
        q = q.reshape(b, nq, h, d // h).transpose(1, 2)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, h, nq, d/h [+ 3])
        if self.value_position:
            if q_pos is None:
                raise ValueError("this attention reads key positions relative to the queries: it needs their xyz")
            feats, mean_pos = out[..., : d // h], out[..., d // h:]
            rel = mean_pos - (q_pos * VALUE_POSITION_SCALE)[:, None]
            out = torch.cat([feats, rel], dim=-1)
        return self.o(out.transpose(1, 2).reshape(b, nq, -1))


class AttentionLayer(nn.Module):
    """Post-LN residual attention with AdaLN on the query (cross- or self-attention).

    ``conditioned=False`` for layers that never see a conditioning signal (the scene encoder's):
    they carry no AdaLN parameters, so every parameter gets a gradient (DDP requires it).
    """

    def __init__(self, dim: int, heads: int, conditioned: bool = True, value_position: bool = False):
        super().__init__()
        self.attn = Attention(dim, heads, value_position)
        self.adaln = AdaLN(dim) if conditioned else None
        self.norm = nn.LayerNorm(dim)

    def forward(self, x, context=None, signal=None, x_rot=None, c_rot=None, context_mask=None, kv=None, queries=None,
                x_pos=None, c_pos=None, extra_kv=None):
        """``queries``: in self-attention, return only the first ``queries`` tokens (all still
        serve as keys and values): exact, and cheaper when the rest would be discarded.
        ``x_pos``/``c_pos``: the tokens' xyz, read by value-position attention only.
        ``extra_kv``: in self-attention, keys and values (``project_kv``) of other tokens, computed
        elsewhere, that the tokens attend to beside themselves (``fps_update`` "per-observation")."""
        q = x if self.adaln is None else self.adaln(x, signal)
        ctx = q if context is None else context
        c_rot = x_rot if context is None else c_rot
        c_pos = x_pos if context is None else c_pos
        if extra_kv is not None:
            if context is not None or kv is not None:
                raise ValueError("extra_kv extends self-attention: it takes no context or kv")
            own = self.attn.project_kv(q, x_rot, x_pos)
            kv = tuple(torch.cat([a, b], dim=2) for a, b in zip(own, extra_kv))
        if queries is not None:
            x, q = x[:, :queries], q[:, :queries]
            x_rot = None if x_rot is None else tuple(r[:, :queries] for r in x_rot)
            x_pos = None if x_pos is None else x_pos[:, :queries]
        return self.norm(x + self.attn(q, ctx, ctx, x_rot, c_rot, context_mask, kv, x_pos, c_pos))


class FeedForwardLayer(nn.Module):
    def __init__(self, dim: int, hidden: int | None = None, conditioned: bool = True):
        super().__init__()
        hidden = hidden or dim
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))
        self.adaln = AdaLN(dim) if conditioned else None
        self.norm = nn.LayerNorm(dim)

    def forward(self, x, signal=None):
        h = x if self.adaln is None else self.adaln(x, signal)
        return self.norm(x + self.net(h))


class Block(nn.Module):
    """Attention + FFN, the unit every stack of the model is made of."""

    def __init__(self, dim: int, heads: int, conditioned: bool = True, value_position: bool = False):
        super().__init__()
        self.attn = AttentionLayer(dim, heads, conditioned, value_position)
        self.ffn = FeedForwardLayer(dim, conditioned=conditioned)

    def forward(self, x, context=None, signal=None, x_rot=None, c_rot=None, context_mask=None, kv=None, queries=None,
                x_pos=None, c_pos=None, extra_kv=None):
        return self.ffn(self.attn(x, context, signal, x_rot, c_rot, context_mask, kv, queries, x_pos, c_pos, extra_kv),
                        signal)

    def context_kv(self, context, c_rot=None, c_pos=None):
        return self.attn.attn.project_kv(context, c_rot, c_pos)


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) -> (..., dim) transformer sinusoidal embedding."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / max(half - 1, 1))
    ang = t.float().unsqueeze(-1) * freq
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def farthest_point_sampling(features: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, k) of ``k`` mutually farthest rows of ``features`` (B, N, C); pure torch (no dgl).

    Deterministic: starts from row 0, as 3DDA's dgl call does. The squared distances come from
    one float64 Gram matrix (|a|^2 + |b|^2 - 2 a.b), so each of the k - 1 picks reads one (B, N)
    row instead of recomputing (B, N, C) differences: the per-pick differences, recorded for
    autograd, had cost a fifth of a desk-cpu training step (8.7x faster now at batch 32). float64
    keeps the picks those of the direct computation (float32 Gram rows differ in near-ties).
    """
    b, n, _ = features.shape
    k = min(k, n)
    idx = torch.zeros(b, k, dtype=torch.long, device=features.device)
    with torch.no_grad():
        x = features.detach().double()
        sq = x.pow(2).sum(-1)
        gram = torch.bmm(x, x.transpose(1, 2))
        ar = torch.arange(b, device=features.device)
        dist = torch.full((b, n), float("inf"), device=features.device)
        last = torch.zeros(b, dtype=torch.long, device=features.device)
        for i in range(1, k):
            d = sq + sq[ar, last].unsqueeze(1) - 2 * gram[ar, last]
            dist = torch.minimum(dist, d)
            last = dist.argmax(-1)
            idx[:, i] = last
    return idx
