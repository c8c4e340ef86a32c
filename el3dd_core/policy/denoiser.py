"""The trajectory denoising transformer (3DDA's head), conditioned by AdaLN on step and proprioception."""

from __future__ import annotations

import math

import torch
from torch import nn

from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.policy.layers import Block, RotaryPositionEncoding3D, farthest_point_sampling, sinusoidal_embedding

GRIPPER_STATE_SIZES = {"pose": 10, "pose-width": 11}  # values of the gripper state each proprio reads


class TrajectoryDenoiser(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d, h = cfg.embedding_dim, cfg.num_heads
        vp = cfg.value_position == "relative"  # the stacks whose keys have xyz read it (layers.Attention)
        self.cfg = cfg
        self.latent = cfg.diffusion == "latent"
        latent_dim = cfg.vae["latent_dim"] if self.latent else 0
        self.traj_in = nn.Linear(latent_dim if self.latent else 3 + cfg.rotation_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d))
        self.proprio_query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.proprio_layers = nn.ModuleList(Block(d, h, conditioned=False, value_position=vp) for _ in range(cfg.num_proprio_layers))
        self.proprio_mlp = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d))
        if cfg.proprio != "position":  # world xyz, 6D rotation, open state (10 values) [, finger width]
            self.state_mlp = nn.Sequential(nn.Linear(GRIPPER_STATE_SIZES[cfg.proprio], d), nn.ReLU(), nn.Linear(d, d))
        self.lang_cross = Block(d, h)
        self.scene_cross = nn.ModuleList(Block(d, h, value_position=vp) for _ in range(cfg.num_scene_cross_layers))
        self.self_attn = nn.ModuleList(Block(d, h, value_position=vp) for _ in range(cfg.num_self_attn_layers))
        self.self_lang = nn.ModuleList(Block(d, h) for _ in range(cfg.num_self_attn_layers - 1))
        self.pos_branch = nn.ModuleList(Block(d, h, value_position=vp) for _ in range(cfg.num_branch_layers))
        self.pos_lang = Block(d, h)
        if self.latent:  # one branch predicts the latent noise; the VAE decodes poses and gripper
            self.latent_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, latent_dim))
        else:
            self.rot_branch = nn.ModuleList(Block(d, h, value_position=vp) for _ in range(cfg.num_branch_layers))
            self.rot_lang = Block(d, h)
            self.pos_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 3))
            self.open_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1))
            self.rot_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, cfg.rotation_dim))
        self.rotary = RotaryPositionEncoding3D(d, cfg.rotary_scale)

    def prepare(self, scene, scene_pos, gripper_pos, lang=None, gripper_state=None, lang_mask=None):
        """``gripper_state`` (B, >= 10): world xyz, 6D rotation, open state, finger width
        (``geometry.trajectory.gripper_state``); the first 10 read when ``proprio`` is "pose", 11 with "pose-width".

        Everything that does not change across denoising steps: computed once per prediction,
        including the keys/values of the constant contexts (scene tokens, language tokens, and with
        ``fps_update`` "per-observation" the FPS tokens of every self-attention layer)."""
        rot = self.rotary
        scene_rot = rot(scene_pos)
        q = self.proprio_query.expand(scene.shape[0], -1, -1)
        g_rot = rot(gripper_pos[:, None])
        for layer in self.proprio_layers:
            q = layer(q, context=scene, x_rot=g_rot, c_rot=scene_rot, x_pos=gripper_pos[:, None], c_pos=scene_pos)
        proprio = self.proprio_mlp(q[:, 0])
        if self.cfg.proprio != "position":
            size = GRIPPER_STATE_SIZES[self.cfg.proprio]
            if gripper_state is None or gripper_state.shape[-1] < size:
                raise ValueError(f"this policy's proprio is {self.cfg.proprio!r}: it needs {size} gripper-state values "
                                 "(world pose and open state, then the finger width)")
            gripper_state = gripper_state[..., :size]
            proprio = proprio + self.state_mlp(gripper_state)
        n_fps = math.ceil(scene.shape[1] / self.cfg.fps_factor)
        idx = farthest_point_sampling(scene, n_fps)
        gather = idx.unsqueeze(-1)
        fps = torch.gather(scene, 1, gather.expand(-1, -1, scene.shape[-1]))
        fps_pos = torch.gather(scene_pos, 1, gather.expand(-1, -1, 3))
        ctx = {"scene": scene, "scene_rot": scene_rot, "scene_pos": scene_pos, "proprio": proprio, "fps": fps,
               "fps_rot": rot(fps_pos), "fps_pos": fps_pos}
        if self.latent:  # latent tokens have no xyz: all sit at the gripper (or the bounds' centre)
            anchor = gripper_pos if self.cfg.latent_position == "gripper" else torch.zeros_like(gripper_pos)
            ctx["latent_pos"] = anchor[:, None].expand(-1, self.cfg.vae["latent_tokens"], -1)
            ctx["latent_rot"] = rot(ctx["latent_pos"])
        ctx["scene_kv"] = [layer.context_kv(scene, scene_rot, scene_pos) for layer in self.scene_cross]
        if self.cfg.fps_update == "per-observation":
            ctx["fps_kv"] = self._fps_stream(fps, ctx["fps_rot"], fps_pos, lang, lang_mask)
        if lang is not None:
            lang_layers = [self.lang_cross, *self.self_lang, self.pos_lang] + ([] if self.latent else [self.rot_lang])
            ctx["lang_kv"] = [layer.context_kv(lang) for layer in lang_layers]
        return ctx

    def forward(self, noisy: torch.Tensor, t: torch.Tensor, ctx: dict, lang: torch.Tensor, lang_mask=None):
        """noisy (B, P, 3 + rot) in normalised units, or latents (B, T, D); t (B,).

        Returns (pos eps, rot eps, open logits), or (latent eps, None, None) for latent diffusion."""
        b, p, _ = noisy.shape
        d = self.cfg.embedding_dim
        signal = self.time_mlp(sinusoidal_embedding(t, d)) + ctx["proprio"]
        x = self.traj_in(noisy) + sinusoidal_embedding(torch.arange(p, device=noisy.device), d)[None]
        x_pos = ctx["latent_pos"] if self.latent else noisy[..., :3]
        x_rot = ctx["latent_rot"] if self.latent else self.rotary(x_pos)
        lkv = ctx.get("lang_kv") or [None] * (len(self.self_lang) + 3)
        skv = ctx.get("scene_kv") or [None] * len(self.scene_cross)
        x = self.lang_cross(x, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[0])
        for layer, kv in zip(self.scene_cross, skv):
            x = layer(x, context=ctx["scene"], signal=signal, x_rot=x_rot, c_rot=ctx["scene_rot"], kv=kv,
                      x_pos=x_pos, c_pos=ctx["scene_pos"])
        if "fps_kv" in ctx:  # fps_update "per-observation"
            return self._heads_over_encoded_fps(x, signal, x_rot, x_pos, ctx["fps_kv"], lang, lang_mask, lkv)
        feats = torch.cat([x, ctx["fps"]], dim=1)
        rots = tuple(torch.cat([a, c], dim=1) for a, c in zip(x_rot, ctx["fps_rot"]))
        poss = torch.cat([x_pos, ctx["fps_pos"]], dim=1)
        for i, layer in enumerate(self.self_attn):
            feats = layer(feats, signal=signal, x_rot=rots, x_pos=poss)
            if i < len(self.self_lang):
                feats = self.self_lang[i](feats, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[1 + i])
        # Only the trajectory tokens' outputs are read after the branches, so their last layer
        # computes those alone (the FPS tokens still serve as keys and values): exact, 12 % of a step's FLOPs.
        pos_f = self._branch(self.pos_branch, feats, signal, rots, poss, p)
        if self.latent:
            pos_f = self.pos_lang(pos_f, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[len(self.self_lang) + 1])
            return self.latent_head(pos_f), None, None
        rot_f = self._branch(self.rot_branch, feats, signal, rots, poss, p)
        pos_f = self.pos_lang(pos_f, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[len(self.self_lang) + 1])
        rot_f = self.rot_lang(rot_f, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[len(self.self_lang) + 2])
        return self.pos_head(pos_f), self.rot_head(rot_f), self.open_head(pos_f)

    def _fps_stream(self, fps, fps_rot, fps_pos, lang, lang_mask) -> dict:
        """The FPS tokens through the self-attention (and language) layers once, unconditioned:
        per layer, their keys and values as the trajectory tokens will read them. A branch's
        last layer's FPS outputs would be read by nothing, so they are not computed."""
        kv = {"self": []}
        for i, layer in enumerate(self.self_attn):
            kv["self"].append(layer.context_kv(fps, fps_rot, fps_pos))
            fps = layer(fps, x_rot=fps_rot, x_pos=fps_pos)
            if i < len(self.self_lang):
                fps = self.self_lang[i](fps, context=lang, context_mask=lang_mask)
        for name in ("pos_branch",) if self.latent else ("pos_branch", "rot_branch"):
            feats, kv[name] = fps, []
            for i, layer in enumerate(getattr(self, name)):
                kv[name].append(layer.context_kv(feats, fps_rot, fps_pos))
                if i + 1 < len(getattr(self, name)):
                    feats = layer(feats, x_rot=fps_rot, x_pos=fps_pos)
        return kv

    def _heads_over_encoded_fps(self, x, signal, x_rot, x_pos, fps_kv, lang, lang_mask, lkv):
        """``forward`` after the scene cross-attention with ``fps_update`` "per-observation": the
        trajectory tokens attend to themselves and to each layer's FPS keys and values."""
        for i, layer in enumerate(self.self_attn):
            x = layer(x, signal=signal, x_rot=x_rot, x_pos=x_pos, extra_kv=fps_kv["self"][i])
            if i < len(self.self_lang):
                x = self.self_lang[i](x, context=lang, signal=signal, context_mask=lang_mask, kv=lkv[1 + i])

        def branch(name):
            f = x
            for layer, kv in zip(getattr(self, name), fps_kv[name]):
                f = layer(f, signal=signal, x_rot=x_rot, x_pos=x_pos, extra_kv=kv)
            return f

        n = len(self.self_lang)
        pos_f = self.pos_lang(branch("pos_branch"), context=lang, signal=signal, context_mask=lang_mask, kv=lkv[n + 1])
        if self.latent:
            return self.latent_head(pos_f), None, None
        rot_f = self.rot_lang(branch("rot_branch"), context=lang, signal=signal, context_mask=lang_mask, kv=lkv[n + 2])
        return self.pos_head(pos_f), self.rot_head(rot_f), self.open_head(pos_f)

    @staticmethod
    def _branch(layers, feats, signal, rots, poss, p: int) -> torch.Tensor:
        """A position/rotation branch over [trajectory; FPS] tokens -> the p trajectory tokens."""
        for i, layer in enumerate(layers):
            feats = layer(feats, signal=signal, x_rot=rots, queries=p if i == len(layers) - 1 else None, x_pos=poss)
        return feats[:, :p]
