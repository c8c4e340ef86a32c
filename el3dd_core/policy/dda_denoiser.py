"""3D Diffuser Actor's denoising head, exactly (``layout = "3dda"``; the ``3dda-calvin`` preset).

The data path is 3DDA's ``DiffusionHead`` (nickgkan/3d_diffuser_actor,
``diffuser_actor/trajectory_optimization/diffuser_actor.py``) plus the proprioception part of its
encoder (``curr_gripper_embed``, ``gripper_context_head``), which depends on the scene tokens:

1. proprioception: one learnt query per history pose, placed at that pose for the rotary terms,
   cross-attends to the scene tokens (3 layers, unconditioned); flattened -> MLP, added to the
   MLP of the sinusoidal diffusion step: the AdaLN signal;
2. the trajectory tokens (Linear of the noisy poses) attend to the language, with a sinusoidal
   index code on the query; the code is then added to the tokens;
3. relative cross-attention to all scene tokens (2 layers), then relative self-attention over
   [trajectory; FPS tokens] (4 layers, language cross-attention before layers 0, 1, 2);
4. position and rotation branches (2 self-attention layers each, language before the first),
   each read at the trajectory tokens through a linear projection and an MLP head; the openness
   head reads the position branch's projected features.

Everything constant across denoising steps (proprioception, FPS, the rotary terms and the keys and
values of the scene and language contexts) is computed once per observation in ``prepare``.
Parameter names are 3DDA's so that ``import_3dda`` maps a checkpoint one to one.
"""

from __future__ import annotations

import torch
from torch import nn

from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.policy.dda_layers import CrossAttentionStack, ParallelCrossAttention, SelfCrossAttentionStack
from el3dd_core.policy.denoiser import GRIPPER_STATE_SIZES
from el3dd_core.policy.layers import RotaryPositionEncoding3D, farthest_point_sampling, sinusoidal_embedding


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return sinusoidal_embedding(t, self.dim)


def mlp(d_in: int, d: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.ReLU(), nn.Linear(d, d_out))


def fps_token_count(num_tokens: int, factor: int) -> int:
    """3DDA keeps ``N // factor`` tokens (800 // 3 = 266), at least one."""
    return max(num_tokens // factor, 1)


class DDADenoiser(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d, h = cfg.embedding_dim, cfg.num_heads
        self.cfg = cfg
        self.latent = cfg.diffusion == "latent"
        latent_dim = cfg.vae["latent_dim"] if self.latent else 0
        # proprioception
        self.curr_gripper_embed = nn.Embedding(cfg.history, d)
        self.gripper_context_head = CrossAttentionStack(d, h, cfg.num_proprio_layers, conditioned=False)
        self.curr_gripper_emb = mlp(d * cfg.history, d, d)
        if cfg.proprio != "position":  # el3dd's extension: the gripper's world pose in the signal
            self.state_mlp = mlp(GRIPPER_STATE_SIZES[cfg.proprio], d, d)
        # the head
        self.traj_encoder = nn.Linear(latent_dim if self.latent else 3 + cfg.rotation_dim, d)
        self.time_emb = nn.Sequential(SinusoidalEmbedding(d), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d))
        self.traj_lang_attention = ParallelCrossAttention(d, h, feed_forward=False)
        self.cross_attn = CrossAttentionStack(d, h, cfg.num_scene_cross_layers)
        n_self = cfg.num_self_attn_layers
        self.self_attn = SelfCrossAttentionStack(d, h, n_self, n_self - 1)
        self.position_self_attn = SelfCrossAttentionStack(d, h, cfg.num_branch_layers, 1)
        self.position_proj = nn.Linear(d, d)
        if self.latent:  # one branch predicts the latent; the VAE decodes poses and gripper
            self.latent_predictor = mlp(d, d, latent_dim)
        else:
            self.position_predictor = mlp(d, d, 3)
            self.openess_predictor = mlp(d, d, 1)
            self.rotation_self_attn = SelfCrossAttentionStack(d, h, cfg.num_branch_layers, 1)
            self.rotation_proj = nn.Linear(d, d)
            self.rotation_predictor = mlp(d, d, cfg.rotation_dim)
        self.relative_pe_layer = RotaryPositionEncoding3D(d, cfg.rotary_scale)

    def _branches(self) -> list[SelfCrossAttentionStack]:
        return [self.position_self_attn] + ([] if self.latent else [self.rotation_self_attn])

    def prepare(self, scene, scene_pos, gripper_pos, lang=None, gripper_state=None, lang_mask=None,
                gripper_history=None) -> dict:
        """Everything that stays fixed across denoising steps.

        scene (B, N, D), scene_pos (B, N, 3) and gripper_pos (B, 3) normalised; ``gripper_history``
        (B, >= history, 3): the normalised positions of the past poses, oldest first, the current
        last (default: the current pose alone)."""
        rot = self.relative_pe_layer
        b = scene.shape[0]
        hist = gripper_pos[:, None] if gripper_history is None else gripper_history
        if hist.shape[1] < self.cfg.history:
            raise ValueError(f"this policy reads {self.cfg.history} gripper poses (history), got {hist.shape[1]}")
        hist = hist[:, hist.shape[1] - self.cfg.history:]
        q = self.curr_gripper_embed.weight[None].expand(b, -1, -1)
        q = self.gripper_context_head(q, scene, x_rot=rot(hist), c_rot=rot(scene_pos))
        idx = farthest_point_sampling(scene, fps_token_count(scene.shape[1], self.cfg.fps_factor))
        return self.context(scene, scene_pos, gripper_pos, q, idx, lang, gripper_state)

    def context(self, scene, scene_pos, gripper_pos, proprio_feats, fps_indices, lang=None, gripper_state=None) -> dict:
        """``prepare`` from the encoder's outputs: the scene tokens, the proprio queries' features
        (B, history, D) and the FPS indices (B, K). Separate so that each stage can be fed a
        reference's own upstream tensors."""
        rot = self.relative_pe_layer
        scene_rot = rot(scene_pos)
        proprio = self.curr_gripper_emb(proprio_feats.flatten(1))
        if self.cfg.proprio != "position":
            size = GRIPPER_STATE_SIZES[self.cfg.proprio]
            if gripper_state is None or gripper_state.shape[-1] < size:
                raise ValueError(f"this policy's proprio is {self.cfg.proprio!r}: it needs {size} gripper-state values")
            proprio = proprio + self.state_mlp(gripper_state[..., :size])
        gather = fps_indices.unsqueeze(-1)
        fps = torch.gather(scene, 1, gather.expand(-1, -1, scene.shape[-1]))
        fps_pos = torch.gather(scene_pos, 1, gather.expand(-1, -1, 3))
        ctx = {"scene": scene, "scene_rot": scene_rot, "scene_pos": scene_pos, "proprio": proprio,
               "proprio_feats": proprio_feats, "fps": fps, "fps_pos": fps_pos, "fps_rot": rot(fps_pos),
               "fps_indices": fps_indices, "scene_kv": self.cross_attn.context_kv(scene, scene_rot)}
        if self.latent:  # latent tokens have no xyz: all sit at the gripper (or the bounds' centre)
            anchor = gripper_pos if self.cfg.latent_position == "gripper" else torch.zeros_like(gripper_pos)
            ctx["latent_pos"] = anchor[:, None].expand(-1, self.cfg.vae["latent_tokens"], -1)
            ctx["latent_rot"] = rot(ctx["latent_pos"])
        if lang is not None:
            ctx["lang_kv"] = {"traj": self.traj_lang_attention.context_kv(lang),
                              "self": self.self_attn.language_kv(lang),
                              "branches": [br.language_kv(lang) for br in self._branches()]}
        return ctx

    def forward(self, noisy: torch.Tensor, t: torch.Tensor, ctx: dict, lang: torch.Tensor, lang_mask=None):
        """noisy (B, P, 3 + rot) in normalised units, or latents (B, T, D); t (B,).

        Returns (pos eps, rot eps, open logits), or (latent prediction, None, None)."""
        b, p, _ = noisy.shape
        lkv = ctx.get("lang_kv") or {"traj": None, "self": None, "branches": [None, None]}
        signal = self.time_emb(t) + ctx["proprio"]
        index_code = sinusoidal_embedding(torch.arange(p, device=noisy.device), self.cfg.embedding_dim)[None]
        x = self.traj_encoder(noisy)
        x = self.traj_lang_attention(x, lang, query_pos=index_code, key_mask=lang_mask, kv=lkv["traj"]) + index_code
        x_rot = ctx["latent_rot"] if self.latent else self.relative_pe_layer(noisy[..., :3])
        x = self.cross_attn(x, ctx["scene"], signal, x_rot, ctx["scene_rot"], kv=ctx.get("scene_kv"))
        feats = torch.cat([x, ctx["fps"]], dim=1)
        rots = tuple(torch.cat([a, c], dim=1) for a, c in zip(x_rot, ctx["fps_rot"]))
        feats = self.self_attn(feats, lang, signal, rots, lkv["self"], lang_mask)
        pos_f = self.position_proj(self.position_self_attn(feats, lang, signal, rots, lkv["branches"][0], lang_mask,
                                                           queries=p))
        if self.latent:
            return self.latent_predictor(pos_f), None, None
        rot_f = self.rotation_proj(self.rotation_self_attn(feats, lang, signal, rots, lkv["branches"][1], lang_mask,
                                                           queries=p))
        return self.position_predictor(pos_f), self.rotation_predictor(rot_f), self.openess_predictor(pos_f)
