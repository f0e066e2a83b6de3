"""The world-action model Pi_theta: one flow model that generates a future video and an action chunk.

Paper section: Problem Formulation (`eq:wam-output`; theta = (theta_v^0, theta_a)). A tiny stand-in
for the paper's Cosmos3 policy with the same interface, small enough to train on a 2-core CPU.

Latents are normalised pixels: every camera image is resized to ``latent_size`` and mapped from
[0, 255] to [-1, 1]; actions are standardised with statistics of the training demonstrations and
padded from 7 to ``action_width`` numbers per step. The joint latent z ``[B, D_z]`` is, in order,
the conditioning frame of every view (clean, frozen while sampling), the H_v future frames of every
view, and the H_a padded action rows. ``mask`` (M) marks the future video and valid action
coordinates, ``action_mask`` (P_a) the valid action coordinates (docs/conventions.md).

Tokens: one per (view, patch) of the conditioning frame, one per (view, patch) tubelet of the H_v
future frames (the patch through time, as Cosmos and Wan compress time into tokens), and the words
of the instruction. The video trunk (theta_v) is a DiT-style transformer over them, conditioned on
the flow time tau by adaptive layer norm; it never sees the action latents, so the video velocity
does not depend on theta_a or on z^a. The action head (theta_a) is a smaller transformer over the
H_a action tokens that cross-attends to the trunk's final hidden states (the pi0 action-expert
layout). During FPO the trunk's output for a fixed (z^(q), tau_q, c) never changes, so it is
computed once (``trunk``) and passed to ``velocity(..., trunk_out=...)`` for every epoch.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import unipc

# The words of the four tasks' instructions; anything else maps to <unk>.
VOCAB = ("<pad>", "<unk>", "close", "the", "laptop", "put", "red", "yellow", "green", "blue", "duck", "in",
         "basket", "push", "t", "to", "target", "nest", "cups")


X_PRED_MIN_SIGMA = 0.05  # the clip of 1 - tau in the video stream's x-prediction (see trunk)
# The native sampler's settings (the authors run UniPC with a flow shift): every caller's default.
UNIPC_STEPS, FLOW_SHIFT = 10, 3.0


@dataclass
class WAMConfig:
    """Every size of the model; kept as ``model.config`` and in checkpoints."""

    image_size: int = 64  # camera images the policy is fed (any size is resized to latent_size)
    latent_size: int = 32  # video latents: normalised pixels at this resolution
    patch: int = 8  # spatial patch of a token
    cameras: tuple = ("front", "wrist")
    chunk: int = 8  # H_a: actions per chunk, one per control step
    control_hz: float = 10.0  # the control rate: action k of a chunk is reached k / control_hz s after its start
    future_frames: int = 4  # H_v: imagined frames, evenly spaced, the last at the chunk's end (0: no video
    #                         stream at all, the pi0-style action-only baseline of the experiments)
    action_dim: int = 7  # six joint targets (rad) + gripper
    action_width: int = 8  # padded width of an action token
    width: int = 128
    depth: int = 4  # video trunk blocks (theta_v)
    head_width: int = 96
    head_depth: int = 2  # action head blocks (theta_a)
    heads: int = 4
    max_words: int = 12
    vocab: tuple = field(default=VOCAB)

    def __post_init__(self):
        self.cameras, self.vocab = tuple(self.cameras), tuple(self.vocab)
        if self.latent_size % self.patch:
            raise ValueError(f"latent_size {self.latent_size} must be a multiple of patch {self.patch}")
        if self.future_frames < 0 or (self.future_frames and self.chunk % self.future_frames):
            raise ValueError(f"chunk {self.chunk} must be a multiple of future_frames {self.future_frames}")
        if self.action_width < self.action_dim:
            raise ValueError(f"action_width {self.action_width} must be >= action_dim {self.action_dim}")
        for name in ("width", "head_width"):
            if getattr(self, name) % self.heads:
                raise ValueError(f"{name} {getattr(self, name)} must be a multiple of heads {self.heads}")


@dataclass
class Condition:
    """c = (o, g): the conditioning frames as latents ``[B, n_cond]`` and instruction word ids."""

    latent: torch.Tensor
    words: torch.Tensor

    def __len__(self):
        return self.latent.shape[0]

    def repeat(self, k: int) -> "Condition":
        """Each row k times in a row (rows i*k .. i*k+k-1 are copies of row i)."""
        return Condition(self.latent.repeat_interleave(k, 0), self.words.repeat_interleave(k, 0))

    def __getitem__(self, idx) -> "Condition":
        return Condition(self.latent[idx], self.words[idx])

    @staticmethod
    def cat(conds) -> "Condition":
        return Condition(torch.cat([c.latent for c in conds]), torch.cat([c.words for c in conds]))


def tokenize(texts, vocab=VOCAB, max_words: int = 12) -> torch.Tensor:
    """Instruction strings to word ids ``[B, max_words]``: lower-case words, <unk> for unknown
    words, <pad> after the end (deterministic: no hashing, no learned tokenizer)."""
    if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
        raise ValueError("instructions must be a list of strings")
    index = {w: i for i, w in enumerate(vocab)}
    ids = torch.zeros(len(texts), max_words, dtype=torch.long)
    for b, text in enumerate(texts):
        words = [index.get(w, 1) for w in re.findall(r"[a-z0-9]+", text.lower())][:max_words]
        ids[b, : len(words)] = torch.tensor(words, dtype=torch.long)
    return ids


def resize_frames(video: torch.Tensor, size: int) -> torch.Tensor:
    """Video ``[..., C, H, W]`` to float ``[..., C, size, size]``, one antialiased bilinear resize."""
    x = video.float()
    if x.shape[-2:] == (size, size):
        return x
    lead = x.shape[:-3]
    return F.interpolate(x.reshape(-1, *x.shape[-3:]), size=(size, size), mode="bilinear", antialias=True,
                         align_corners=False).reshape(*lead, x.shape[-3], size, size)


def video_frames(images, size: int) -> torch.Tensor:
    """uint8 camera images ``[T, V, H, W, 3]`` to uint8 video frames ``[T, V, 3, size, size]`` (the same resize)."""
    return resize_frames(torch.as_tensor(images).permute(0, 1, 4, 2, 3), size).round().clamp(0, 255).to(torch.uint8)


def to_latent_frames(video: torch.Tensor, size: int) -> torch.Tensor:
    """Video ``[..., C, H, W]`` on [0, 255] to normalised latent frames ``[..., C, size, size]`` in [-1, 1]."""
    return resize_frames(video, size) / 127.5 - 1.0


def _sinusoidal(tau: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=tau.device) / half)
    ang = 1000.0 * tau.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], -1)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int, ctx_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(ctx_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x, ctx=None):
        B, S, D = x.shape
        ctx = x if ctx is None else ctx
        q = self.q(x).reshape(B, S, self.heads, -1).transpose(1, 2)
        k, v = self.kv(ctx).reshape(B, ctx.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, S, D))


class _Block(nn.Module):
    """A DiT block with adaLN-Zero modulation from the tau embedding; optional cross-attention."""

    def __init__(self, dim: int, heads: int, ctx_dim: int | None = None):
        super().__init__()
        self.attn = _Attention(dim, heads)
        self.cross = _Attention(dim, heads, ctx_dim) if ctx_dim else None
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.n_mod = 9 if ctx_dim else 6
        self.mod = nn.Linear(dim, self.n_mod * dim)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x, c, ctx=None):
        m = self.mod(F.silu(c))[:, None].chunk(self.n_mod, -1)
        norm = lambda t, i: F.layer_norm(t, t.shape[-1:]) * (1 + m[i + 1]) + m[i]  # noqa: E731
        x = x + m[2] * self.attn(norm(x, 0))
        x = x + m[5] * self.mlp(norm(x, 3))
        if self.cross is not None:
            x = x + m[8] * self.cross(norm(x, 6), ctx)
        return x


class _Final(nn.Module):
    """Modulated layer norm and a zero-initialised linear read-out (DiT's final layer)."""

    def __init__(self, dim: int, out: int):
        super().__init__()
        self.mod = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, out)
        for lin in (self.mod, self.out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x, c):
        shift, scale = self.mod(F.silu(c))[:, None].chunk(2, -1)
        return self.out(F.layer_norm(x, x.shape[-1:]) * (1 + scale) + shift)


class _TimeEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, tau):
        return self.mlp(_sinusoidal(tau, self.dim))


class _VideoTrunk(nn.Module):
    """theta_v^0: tokens of the conditioning frames, the future tubelets and the words."""

    def __init__(self, cfg: WAMConfig):
        super().__init__()
        V, p, n = len(cfg.cameras), cfg.patch, cfg.latent_size // cfg.patch
        self.cond_in = nn.Linear(3 * p * p, cfg.width)
        H_v = cfg.future_frames
        self.fut_in = nn.Linear(H_v * 3 * p * p, cfg.width) if H_v else None
        self.words = nn.Embedding(len(cfg.vocab), cfg.width)
        self.pos = nn.Parameter(0.02 * torch.randn((2 if H_v else 1) * V * n * n + cfg.max_words, cfg.width))
        self.time = _TimeEmbedding(cfg.width)
        self.blocks = nn.ModuleList(_Block(cfg.width, cfg.heads) for _ in range(cfg.depth))
        self.final = _Final(cfg.width, H_v * 3 * p * p) if H_v else None

    def forward(self, cond_tokens, fut_tokens, words, tau):
        video = [self.fut_in(fut_tokens)] if self.fut_in is not None else []
        x = torch.cat([self.cond_in(cond_tokens), *video, self.words(words)], 1) + self.pos
        c = self.time(tau)
        for blk in self.blocks:
            x = blk(x, c)
        n = cond_tokens.shape[1]
        return (self.final(x[:, n: 2 * n], c) if video else None), x


class _ActionHead(nn.Module):
    """theta_a: H_a action tokens cross-attending to the trunk's hidden states."""

    def __init__(self, cfg: WAMConfig):
        super().__init__()
        self.inp = nn.Linear(cfg.action_width, cfg.head_width)
        self.pos = nn.Parameter(0.02 * torch.randn(cfg.chunk, cfg.head_width))
        self.time = _TimeEmbedding(cfg.head_width)
        self.blocks = nn.ModuleList(_Block(cfg.head_width, cfg.heads, cfg.width) for _ in range(cfg.head_depth))
        self.final = _Final(cfg.head_width, cfg.action_width)

    def forward(self, a, tau, feats):
        x = self.inp(a) + self.pos
        c = self.time(tau)
        for blk in self.blocks:
            x = blk(x, c, feats)
        return self.final(x, c)


def _patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """[B, T, V, C, L, L] -> [B, V * (L/p)^2, T * C * p * p]: one token per (view, patch) through time."""
    B, T, V, C, L, _ = x.shape
    n = L // p
    x = x.reshape(B, T, V, C, n, p, n, p).permute(0, 2, 4, 6, 1, 3, 5, 7)
    return x.reshape(B, V * n * n, T * C * p * p)


def _unpatchify(tokens: torch.Tensor, T: int, V: int, C: int, L: int, p: int) -> torch.Tensor:
    B, n = tokens.shape[0], L // p
    x = tokens.reshape(B, V, n, n, T, C, p, p).permute(0, 4, 1, 5, 2, 6, 3, 7)
    return x.reshape(B, T, V, C, L, L)


class WorldActionModel(nn.Module):
    """Pi_theta of `eq:wam-output`: z ~ Pi(. | o, g), (V^C, a) = D(z)."""

    def __init__(self, config: WAMConfig | None = None):
        super().__init__()
        self.config = cfg = config or WAMConfig()
        V, L = len(cfg.cameras), cfg.latent_size
        self.n_cond = V * 3 * L * L
        self.n_fut = cfg.future_frames * self.n_cond
        self.n_act = cfg.chunk * cfg.action_width
        self.dim = self.n_cond + self.n_fut + self.n_act
        valid = torch.zeros(cfg.chunk, cfg.action_width, dtype=torch.bool)
        valid[:, : cfg.action_dim] = True
        action_mask = torch.cat([torch.zeros(self.n_cond + self.n_fut, dtype=torch.bool), valid.flatten()])
        mask = action_mask.clone()
        mask[self.n_cond: self.n_cond + self.n_fut] = True
        self.register_buffer("mask", mask, persistent=False)
        self.register_buffer("action_mask", action_mask, persistent=False)
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.trunk_net = _VideoTrunk(cfg)
        self.head = _ActionHead(cfg)

    # ---------------------------------------------------------------- parameters theta = (theta_v, theta_a)
    def video_parameters(self):
        """theta_v^0: everything that generates video (frozen during RL)."""
        return list(self.trunk_net.parameters())

    def action_parameters(self):
        """theta_a: the action head, the only part FPO updates."""
        return list(self.head.parameters())

    def freeze_video(self):
        for p in self.video_parameters():
            p.requires_grad_(False)
        return self

    @property
    def device(self):
        return self.action_mean.device

    def video_times(self) -> list:
        """Control steps (from the conditioning observation) of the H_v imagined frames."""
        H_v = self.config.future_frames
        return [self.config.chunk // H_v * (i + 1) for i in range(H_v)]

    # ---------------------------------------------------------------- normalisation and the decoder D
    def set_action_stats(self, actions) -> None:
        """Standardisation of the actions from training data ``[..., 7]`` (stored in checkpoints)."""
        a = torch.as_tensor(np.asarray(actions), dtype=torch.float32).reshape(-1, self.config.action_dim)
        self.action_mean.copy_(a.mean(0))
        self.action_std.copy_(a.std(0).clamp_min(0.05))  # a constant gripper must not blow up

    def condition(self, images, instructions) -> Condition:
        """c = (o, g) from uint8 images ``[B, V, H, W, 3]`` (camera order of the config) and B strings."""
        imgs = torch.as_tensor(np.asarray(images))
        V = len(self.config.cameras)
        if imgs.dtype != torch.uint8 or imgs.ndim != 5 or imgs.shape[1] != V or imgs.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [B, {V}, H, W, 3] (views {self.config.cameras}), got "
                             f"{imgs.dtype} {tuple(imgs.shape)}")
        if isinstance(instructions, str) or len(instructions) != imgs.shape[0]:
            raise ValueError(f"instructions must be a list of {imgs.shape[0]} strings")
        frames = to_latent_frames(imgs.to(self.device).permute(0, 1, 4, 2, 3), self.config.latent_size)
        words = tokenize(list(instructions), self.config.vocab, self.config.max_words).to(self.device)
        return Condition(frames.reshape(len(imgs), -1), words)

    def encode(self, video: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The joint latent ``[B, D_z]`` of a video ``[B, 1 + H_v, V, C, H, W]`` on [0, 255] (frame 0
        the conditioning observation) and physical actions ``[B, H_a, 7]``; padding is zero."""
        cfg, B = self.config, video.shape[0]
        want = (1 + cfg.future_frames, len(cfg.cameras), 3)
        if video.ndim != 6 or tuple(video.shape[1:4]) != want:
            raise ValueError(f"video must be [B, {want[0]}, {want[1]}, 3, H, W], got {tuple(video.shape)}")
        if actions.shape != (B, cfg.chunk, cfg.action_dim):
            raise ValueError(f"actions must be [{B}, {cfg.chunk}, {cfg.action_dim}], got {tuple(actions.shape)}")
        lat = to_latent_frames(video.to(self.device), cfg.latent_size)
        a = (actions.to(self.device).float() - self.action_mean) / self.action_std
        a = F.pad(a, (0, cfg.action_width - cfg.action_dim))
        return torch.cat([lat.reshape(B, -1), a.reshape(B, -1)], 1)

    def decode(self, z: torch.Tensor):
        """D of `eq:wam-output`: z to (video ``[B, 1 + H_v, V, 3, L, L]`` on [0, 255], frame 0 the
        conditioning observation; physical actions ``[B, H_a, 7]``, gripper clipped to [0, 1])."""
        cfg = self.config
        z = self._check_z(z)
        V, L = len(cfg.cameras), cfg.latent_size
        video = (z[:, : self.n_cond + self.n_fut].reshape(-1, 1 + cfg.future_frames, V, 3, L, L) + 1.0) * 127.5
        a = z[:, self.n_cond + self.n_fut:].reshape(-1, cfg.chunk, cfg.action_width)[..., : cfg.action_dim]
        a = a * self.action_std + self.action_mean
        a = torch.cat([a[..., :-1], a[..., -1:].clamp(0.0, 1.0)], -1)
        return video.clamp(0.0, 255.0), a

    def _check_z(self, z):
        if not isinstance(z, torch.Tensor) or z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(f"z must be a tensor [B, D_z={self.dim}], got {tuple(getattr(z, 'shape', ()))}")
        return z

    # ---------------------------------------------------------------- the velocity field
    def trunk(self, z: torch.Tensor, tau: torch.Tensor, cond: Condition):
        """The video trunk's work on (z, tau, c): (future-video velocity ``[B, n_fut]``, hidden
        states). Independent of theta_a and of the action latents; cache it while theta_a trains.
        The trunk predicts the clean frames x0 and returns v = (x0 - z) / (1 - tau), with 1 - tau
        clipped at X_PRED_MIN_SIGMA (x-prediction, as in JiT): a token of width 128 cannot carry
        the per-pixel noise of a 768-number tubelet, which a direct velocity must cancel, but it
        can carry a clean image; the noise then enters exactly through z. x0 is predicted as a
        change of the conditioning frame (zero at initialisation: the future starts as a copy of
        the present, as a video predictor should)."""
        cfg = self.config
        V, L, p = len(cfg.cameras), cfg.latent_size, cfg.patch
        z = self._check_z(z)
        if tau.shape != (z.shape[0],) or len(cond) != z.shape[0]:
            raise ValueError(f"tau {tuple(tau.shape)} and cond ({len(cond)}) must match z's batch {z.shape[0]}")
        cond_tok = _patchify(z[:, : self.n_cond].reshape(-1, 1, V, 3, L, L), p)
        if not cfg.future_frames:  # the action-only baseline: the trunk only reads the condition
            return z[:, :0], self.trunk_net(cond_tok, None, cond.words, tau)[1]
        fut_tok = _patchify(z[:, self.n_cond: self.n_cond + self.n_fut].reshape(-1, cfg.future_frames, V, 3, L, L), p)
        x_tok, feats = self.trunk_net(cond_tok, fut_tok, cond.words, tau)
        change = _unpatchify(x_tok, cfg.future_frames, V, 3, L, p)
        x0 = (z[:, : self.n_cond].reshape(-1, 1, V, 3, L, L) + change).reshape(z.shape[0], -1)
        z_fut = z[:, self.n_cond: self.n_cond + self.n_fut]
        return (x0 - z_fut) / (1.0 - tau[:, None]).clamp_min(X_PRED_MIN_SIGMA), feats

    def velocity(self, z: torch.Tensor, tau: torch.Tensor, cond: Condition, trunk_out=None) -> torch.Tensor:
        """v_theta(z, tau | c) ``[B, D_z]`` (`eq:flow-ode`): zero on conditioning and padding
        coordinates. ``trunk_out`` is a cached ``trunk(z, tau, cond)`` for the same inputs."""
        v_fut, feats = self.trunk(z, tau, cond) if trunk_out is None else trunk_out
        cfg = self.config
        a = z[:, self.n_cond + self.n_fut:].reshape(-1, cfg.chunk, cfg.action_width)
        v_a = self.head(a, tau, feats)
        v_a = F.pad(v_a[..., : cfg.action_dim], (0, cfg.action_width - cfg.action_dim))
        return torch.cat([torch.zeros_like(z[:, : self.n_cond]), v_fut, v_a.reshape(z.shape[0], -1)], 1)

    # ---------------------------------------------------------------- sampling and training
    @torch.no_grad()
    def sample_latent(self, cond: Condition, generator=None, num_steps: int = UNIPC_STEPS, shift: float = FLOW_SHIFT,
                      order: int = 2, noise: torch.Tensor | None = None):
        """z ~ Pi^z(. | c) with the native UniPC sampler; conditioning frames and padding frozen.
        The starting ``noise [B, D_z]`` is drawn with ``generator`` unless given."""
        B = len(cond)
        noise = (torch.randn(B, self.dim, generator=generator) if noise is None else noise).to(self.device)
        frozen = ~self.mask
        value = torch.zeros(B, self.dim, device=self.device)
        value[:, : self.n_cond] = cond.latent
        return unipc.unipc_sample(lambda z, t: self.velocity(z, t, cond), noise, unipc.time_grid(num_steps, shift),
                                  order=order, frozen_mask=frozen, frozen_value=value)

    @torch.no_grad()
    def sample(self, images, instruction, generator=None, num_steps: int = UNIPC_STEPS, shift: float = FLOW_SHIFT):
        """`eq:wam-output` from observations: (z ``[B, D_z]``, video ``[B, 1 + H_v, V, 3, L, L]``,
        actions ``[B, H_a, 7]``). ``instruction`` is one string for all or a list of B strings."""
        B = len(images)
        texts = [instruction] * B if isinstance(instruction, str) else instruction
        z = self.sample_latent(self.condition(images, texts), generator, num_steps, shift)
        video, actions = self.decode(z)
        return z, video, actions

    def sft_loss(self, batch: dict, generator=None, video: bool = True) -> torch.Tensor:
        """Joint conditional flow matching on M (SFT): the mean squared velocity error over the
        future-video coordinates plus that over the valid action coordinates (each stream averaged
        on its own, so 56 action numbers are not drowned by thousands of pixels); ``video=False``:
        the action term alone (RL's demonstration anchor, which trains only the action head).
        ``batch``: ``video [B, 1 + H_v, V, 3, H, W]`` on [0, 255], ``actions [B, H_a, 7]``,
        ``instructions`` (B strings)."""
        z = self.encode(batch["video"], batch["actions"])
        B = z.shape[0]
        cond = Condition(z[:, : self.n_cond], tokenize(batch["instructions"], self.config.vocab,
                                                       self.config.max_words).to(self.device))
        tau = torch.rand(B, generator=generator).to(self.device)
        eps = torch.randn(B, self.dim, generator=generator).to(self.device)
        z_tau = torch.where(self.mask, tau[:, None] * z + (1 - tau[:, None]) * eps, z)
        err = (self.velocity(z_tau, tau, cond) - (z - eps)).pow(2)
        video_coords = self.mask & ~self.action_mask
        # The video term weighted by (1 - tau)^2 is the error of the predicted clean frames.
        w = (1.0 - tau[:, None]).clamp_min(X_PRED_MIN_SIGMA) ** 2
        video_loss = (w * err[:, video_coords]).mean() if self.n_fut and video else 0.0
        return video_loss + err[:, self.action_mask].mean()
