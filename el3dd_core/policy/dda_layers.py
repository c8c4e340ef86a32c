"""3D Diffuser Actor's own building blocks, for the ``layout = "3dda"`` model (the ``3dda-calvin`` preset).

Each block computes what the block of the same name in 3DDA's code (nickgkan/3d_diffuser_actor,
``diffuser_actor/utils/layers.py`` and ``multihead_custom_attention.py``) computes, and its
parameters carry the same names (``in_proj_weight``, ``norm_122``, ...; AdaLN is ``layers.AdaLN``, whose
``proj`` is 3DDA's ``modulation``), so that a 3DDA checkpoint maps onto this model one to one
(``policy/import_3dda.py``). The
conformance tests compare them against 3DDA's recorded outputs (``tests/test_3dda_parity.py``).

What 3DDA does, and ``layers.py``'s compact blocks do differently:
- attention projects query, key and value with one packed ``in_proj_weight`` and bias (the key bias
  is not redundant here: after the rotary rotation it depends on the key's position);
- AdaLN modulates only the query of an attention; keys and values, and the residual, are the
  unmodulated tokens;
- the feed-forward modulates its input and its residual adds the *modulated* input;
- the vision-language layers (``ParallelCrossAttention``) have dropout 0.1 and a 4x-wide
  feed-forward; every other layer has no dropout and a feed-forward as wide as the tokens.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from el3dd_core.policy.layers import AdaLN, apply_rotary


class MultiheadAttention(nn.Module):
    """Multi-head attention with 3DDA's packed projections and rotary terms over all channels.

    The rotary rotation acts on the whole projected query and key (all ``dim`` channels, x/y/z
    blocks of dim/3) before the head split, as 3DDA's attention does. Batch-first throughout, so
    the samples of a batch never mix (3DDA's denoiser hands its language keys over batch-first to
    an attention that reads them sequence-first, which mixes the samples of a batch above size 1;
    its batch-1 outputs are the reference here).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def project_kv(self, context: torch.Tensor, c_rot=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Head-split keys and values of a context: computed once where the context is constant."""
        d = context.shape[-1]
        k, v = F.linear(context, self.in_proj_weight[d:], self.in_proj_bias[d:]).chunk(2, dim=-1)
        if c_rot is not None:
            k = apply_rotary(k, *c_rot)
        return self._heads(k), self._heads(v)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.reshape(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, query, context=None, q_rot=None, c_rot=None, kv=None, key_mask=None) -> torch.Tensor:
        d = query.shape[-1]
        q = F.linear(query, self.in_proj_weight[:d], self.in_proj_bias[:d]) * (d // self.heads) ** -0.5
        if q_rot is not None:
            q = apply_rotary(q, *q_rot)
        k, v = kv if kv is not None else self.project_kv(context, c_rot)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(self._heads(q), k, v, attn_mask=mask, dropout_p=p, scale=1.0)
        b, _, n, _ = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, d))


class RelativeAttentionLayer(nn.Module):
    """Post-norm residual attention; AdaLN (when conditioned) on the query only.

    With ``context=None`` it is self-attention over the unmodulated tokens. ``queries`` returns
    only the first ``queries`` tokens (all still serve as keys and values): exact, and cheaper
    where the rest are discarded."""

    def __init__(self, dim: int, heads: int, conditioned: bool = True):
        super().__init__()
        self.multihead_attn = MultiheadAttention(dim, heads)
        self.norm = nn.LayerNorm(dim)
        if conditioned:
            self.adaln = AdaLN(dim)

    def forward(self, x, context=None, signal=None, x_rot=None, c_rot=None, kv=None, key_mask=None, queries=None):
        if context is None and kv is None:
            context, c_rot = x, x_rot
        if queries is not None:
            x = x[:, :queries]
            x_rot = None if x_rot is None else tuple(r[:, :queries] for r in x_rot)
        q = self.adaln(x, signal) if signal is not None else x
        return self.norm(x + self.multihead_attn(q, context, x_rot, c_rot, kv, key_mask))

    def context_kv(self, context, c_rot=None):
        return self.multihead_attn.project_kv(context, c_rot)


class FeedforwardLayer(nn.Module):
    """AdaLN on the input (when conditioned), two linear layers, the residual adds the modulated input."""

    def __init__(self, dim: int, hidden: int, conditioned: bool = True):
        super().__init__()
        self.linear1, self.linear2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.norm = nn.LayerNorm(dim)
        nn.init.xavier_uniform_(self.linear1.weight)
        nn.init.xavier_uniform_(self.linear2.weight)
        if conditioned:
            self.adaln = AdaLN(dim)

    def forward(self, x, signal=None):
        if signal is not None:
            x = self.adaln(x, signal)
        return self.norm(x + self.linear2(F.relu(self.linear1(x))))


class CrossAttentionStack(nn.Module):
    """``num_layers`` x (attention to a context, feed-forward): 3DDA's FFWRelativeCrossAttentionModule."""

    def __init__(self, dim: int, heads: int, num_layers: int, conditioned: bool = True):
        super().__init__()
        self.attn_layers = nn.ModuleList(RelativeAttentionLayer(dim, heads, conditioned) for _ in range(num_layers))
        self.ffw_layers = nn.ModuleList(FeedforwardLayer(dim, dim, conditioned) for _ in range(num_layers))

    def context_kv(self, context, c_rot=None) -> list:
        return [layer.context_kv(context, c_rot) for layer in self.attn_layers]

    def forward(self, x, context, signal=None, x_rot=None, c_rot=None, kv=None):
        kv = kv or [None] * len(self.attn_layers)
        for attn, ffw, layer_kv in zip(self.attn_layers, self.ffw_layers, kv):
            x = ffw(attn(x, context, signal, x_rot, c_rot, layer_kv), signal)
        return x


def language_layer_indices(num_self: int, num_cross: int) -> list[int]:
    """Before which self-attention layers 3DDA puts a language cross-attention: the integer parts
    of ``linspace(0, num_self, num_cross + 1)`` (4 and 3 -> 0, 1, 2; 2 and 1 -> 0)."""
    if num_cross == 0:
        return []
    idx = [int(num_self * i / num_cross) for i in range(num_cross + 1)]
    return sorted({i for i in idx if i < num_self})


class SelfCrossAttentionStack(nn.Module):
    """3DDA's FFWRelativeSelfCrossAttentionModule: per layer, [language cross-attention], relative
    self-attention, feed-forward; the language layers sit where ``language_layer_indices`` says."""

    def __init__(self, dim: int, heads: int, num_self: int, num_cross: int):
        super().__init__()
        where = set(language_layer_indices(num_self, num_cross))
        self.self_attn_layers = nn.ModuleList(RelativeAttentionLayer(dim, heads) for _ in range(num_self))
        # None where a layer has no language step, so the state-dict indices are 3DDA's.
        self.cross_attn_layers = nn.ModuleList(RelativeAttentionLayer(dim, heads) if i in where else None
                                               for i in range(num_self))
        self.ffw_layers = nn.ModuleList(FeedforwardLayer(dim, dim) for _ in range(num_self))

    def language_kv(self, lang) -> list:
        return [None if layer is None else layer.context_kv(lang) for layer in self.cross_attn_layers]

    def forward(self, x, lang, signal, x_rot, lang_kv=None, lang_mask=None, queries=None):
        lang_kv = lang_kv or [None] * len(self.self_attn_layers)
        last = len(self.self_attn_layers) - 1
        for i, (sa, ca, ffw) in enumerate(zip(self.self_attn_layers, self.cross_attn_layers, self.ffw_layers)):
            if ca is not None:
                x = ca(x, lang, signal, kv=lang_kv[i], key_mask=lang_mask)
            # The last layer's keys and values come from every token, its queries from the first few.
            x = ffw(sa(x, signal=signal, x_rot=x_rot, queries=queries if i == last else None), signal)
        return x


class ParallelCrossAttention(nn.Module):
    """One of 3DDA's ParallelAttention layers as its CALVIN model uses them: the tokens attend to a
    context (the language), dropout 0.1 on the attention weights and the output, post-norm
    (``norm_12``), then optionally a 4x-wide feed-forward with dropout (``ffn_12``, ``norm_122``).

    ``query_pos`` (3DDA's ``seq1_sem_pos``) is added to the query only; the residual adds the tokens
    without it. No AdaLN."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.1, feed_forward: bool = True):
        super().__init__()
        self.cross_12 = MultiheadAttention(dim, heads, dropout)
        self.dropout_12 = nn.Dropout(dropout)
        self.norm_12 = nn.LayerNorm(dim)
        self.feed_forward = feed_forward
        if feed_forward:
            self.ffn_12 = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(), nn.Dropout(dropout),
                                        nn.Linear(4 * dim, dim), nn.Dropout(dropout))
            self.norm_122 = nn.LayerNorm(dim)

    def context_kv(self, context):
        return self.cross_12.project_kv(context)

    def forward(self, x, context, query_pos=None, key_mask=None, kv=None):
        q = x if query_pos is None else x + query_pos
        x = self.norm_12(x + self.dropout_12(self.cross_12(q, context, kv=kv, key_mask=key_mask)))
        if self.feed_forward:
            x = self.norm_122(x + self.ffn_12(x))
        return x
