"""The frozen action-conditioned world model W_phi0: what would these commands actually produce?

Paper section: Problem Formulation (`eq:world-consequence`, V^W = W(o, T_a(a))) and Closed-Loop
Cross-Model Rollout (the model keeps image and pose histories within a rollout). A tiny stand-in
for Ctrl-World with its interface: it sees the current multi-view frame plus a short history of
frames and end-effector poses, and the future ``tool0`` poses and gripper commands at its own
rate (not the WAM's joint targets: converting is T_a's job, in rollout.py).

Two ways to train the same network (``WMConfig.generative``):

- regression: the conditional mean of the future frames, in one call. Where the inputs fit several
  futures (the gripper pushes the lid, or passes just above it) the mean blends them into a ghost.
- generative: conditional flow matching over the future frames (tau = 0 noise, 1 data, as
  everywhere here): the network also sees the noisy future z_tau and tau, predicts the clean
  frames, and ``predict`` integrates the flow with UniPC in ``sample_steps`` steps from noise drawn
  with the caller's ``generator``, so a sample commits to one future. One step gives the
  prediction from pure noise, the regression's mean again. With ``change_std`` = s > 0 the flow
  runs instead over u = (frames - current frame) / s, the change scaled to about unit variance
  (pixels that stay put are u = 0, not data as far from the noise as any other), and the clean u
  is preconditioned as in EDM (Karras et al. 2022): the network sees z_tau scaled to unit
  variance, and u = c_skip z_tau + c_out F, c_skip and c_out those of the best linear guess of u
  from z_tau for u ~ N(0, 1). Near tau = 1 the guess is then the noisy input itself, which a
  network without the skip has to learn to pass through.

Either way each frame is predicted as a change of the current frame (zero-initialised, so an
untrained model is the copy-the-last-frame baseline that a trained one must beat; untrained, a
flow over the change samples that frame plus a change drawn from N(0, s^2)).

Two networks (``WMConfig.arch``):

- ``patch``: one token per (view, patch), holding that patch in the history and current frames
  (and in the noisy future), and one per pose (history, then future), in a pre-norm transformer;
  each patch token reads out its patch in all T_w future frames.
- ``unet``: a convolutional U-Net per view (DIAMOND's design for pixel-space world models): the
  history, current (and noisy future) frames stacked on the channel axis (with ``coords`` also
  each pixel's row and column, so that a convolution knows where it is), three resolutions with
  skips, and the poses (and tau) as one vector that scales and shifts every block's group norm
  (adaptive group norm). Convolutions see every pixel where the transformer sees patches.

Poses are ``[..., 7]`` = position (m) + rotation vector + gripper in [0, 1]; inside, the rotation
becomes the continuous 6-d form (two matrix columns).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import unipc


@dataclass
class WMConfig:
    """Every size of the world model; kept as ``model.config`` and in checkpoints."""

    image_size: int = 32  # frames in and out at this resolution (inputs of other sizes are resized)
    patch: int = 8
    cameras: tuple = ("front", "wrist")
    frames: int = 8  # T_w: frames predicted per call, at t = 1/frame_hz .. frames/frame_hz
    frame_hz: float = 10.0
    pose_hz: float = 20.0  # the rate of its pose input (the WAM acts at the control rate)
    history_frames: int = 1  # past frames (1/frame_hz apart) besides the current one
    history_poses: int = 4  # past poses (1/pose_hz apart), the last one the current pose
    arch: str = "unet"  # the network: "unet" or "patch" (transformer) (module docstring); train.py's default
    width: int = 40  # unet: channels at full resolution (x2, x4 below); patch: token width
    depth: int = 2  # unet: blocks per resolution; patch: transformer blocks
    coords: bool = False  # unet: two more input channels, each pixel's row and column on [-1, 1] (CoordConv; on in train.py)
    heads: int = 4
    generative: bool = False  # flow matching over the future frames instead of regression (module docstring)
    sample_steps: int = 4  # UniPC steps of a generative model's predict
    change_std: float = 0.0  # generative: 0, a flow over the frames; s > 0, over their change / s (module docstring)
    change_weight: float = 3.0  # extra loss weight of a pixel per unit of change (normalised units), see loss

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        if self.sample_steps < 1:
            raise ValueError(f"sample_steps must be >= 1, got {self.sample_steps}")
        if self.change_weight < 0:
            raise ValueError(f"change_weight must be >= 0, got {self.change_weight}")
        if self.change_std < 0 or (self.change_std and not self.generative):
            raise ValueError(f"change_std must be 0, or > 0 for a generative model, got {self.change_std}")
        if self.arch not in ("patch", "unet"):
            raise ValueError(f"arch must be 'patch' or 'unet', got {self.arch!r}")
        if self.coords and self.arch != "unet":
            raise ValueError("coords are input channels of a unet (a patch transformer has position embeddings)")
        if self.arch == "patch" and self.image_size % self.patch:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch {self.patch}")
        if self.arch == "unet" and (self.image_size % 4 or self.width % 8):
            raise ValueError(f"a unet needs image_size a multiple of 4 and width a multiple of 8, got "
                             f"{self.image_size} and {self.width}")
        if self.arch == "patch" and self.width % self.heads:
            raise ValueError(f"width {self.width} must be a multiple of heads {self.heads}")
        if (self.frames * self.pose_hz / self.frame_hz) % 1:
            raise ValueError("frames * pose_hz / frame_hz must be an integer (poses per call)")

    @property
    def future_poses(self) -> int:
        return int(self.frames * self.pose_hz / self.frame_hz)

    def accepts_critic(self, critic: "WMConfig") -> bool:
        """Whether a model of config ``critic`` can score this model's consequences (``--critic``): a
        regression model that predicts the same frames from the same inputs."""
        layout = lambda c: (c.image_size, c.cameras, c.frames, c.frame_hz, c.pose_hz, c.history_frames,  # noqa: E731
                            c.history_poses)
        return not critic.generative and layout(critic) == layout(self)


def _rotvec_to_6d(rv: torch.Tensor) -> torch.Tensor:
    """Rotation vectors ``[..., 3]`` to the first two columns of their matrices ``[..., 6]``."""
    angle = rv.norm(dim=-1, keepdim=True)
    k = rv / angle.clamp_min(1e-12)
    x, y, z = k.unbind(-1)
    s, c = angle.sin(), angle.cos()
    zeros = torch.zeros_like(x)
    K = torch.stack([zeros, -z, y, z, zeros, -x, -y, x, zeros], -1).reshape(*rv.shape[:-1], 3, 3)
    R = torch.eye(3, dtype=rv.dtype, device=rv.device) + s[..., None] * K + (1 - c[..., None]) * (K @ K)
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)


def _time_embedding(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features ``[B, dim]`` of flow times ``tau [B]`` in [0, 1]."""
    half = dim // 2
    freqs = torch.exp(-np.log(1000.0) * torch.arange(half, device=tau.device) / half)
    ang = 1000.0 * tau.float()[:, None] * freqs
    return torch.cat([ang.sin(), ang.cos()], -1)


class _Block(nn.Module):
    """A U-Net residual block: group norm, SiLU, 3x3 convolution, twice; the second norm's scale
    and shift come from the conditioning vector (adaptive group norm)."""

    def __init__(self, c_in: int, c_out: int, c_cond: int):
        super().__init__()
        self.norm1, self.conv1 = nn.GroupNorm(8, c_in), nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2, self.conv2 = nn.GroupNorm(8, c_out, affine=False), nn.Conv2d(c_out, c_out, 3, padding=1)
        self.film = nn.Linear(c_cond, 2 * c_out)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, c):
        h = self.conv1(F.silu(self.norm1(x)))
        scale, shift = self.film(c)[:, :, None, None].chunk(2, 1)
        return self.skip(x) + self.conv2(F.silu(self.norm2(h) * (1 + scale) + shift))


class _UNet(nn.Module):
    """Resolutions S, S/2, S/4 with ``width`` x 1, 2, 4 channels and ``depth`` blocks each on the
    way down and up, the skips concatenated; the output convolution starts at zero."""

    def __init__(self, c_in: int, c_out: int, width: int, depth: int, c_cond: int):
        super().__init__()
        chans = [width, 2 * width, 4 * width]
        self.stem = nn.Conv2d(c_in, width, 3, padding=1)
        self.down, self.up, c = nn.ModuleList(), nn.ModuleList(), width
        for ch in chans:
            self.down.append(nn.ModuleList([_Block(c if i == 0 else ch, ch, c_cond) for i in range(depth)]))
            c = ch
        for level, ch in reversed(list(enumerate(chans))):
            below = chans[min(level + 1, 2)]
            self.up.append(nn.ModuleList([_Block((below + ch) if i == 0 else ch, ch, c_cond) for i in range(depth)]))
        self.out = nn.Sequential(nn.GroupNorm(8, width), nn.SiLU(), nn.Conv2d(width, c_out, 3, padding=1))
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)

    def forward(self, x, c):
        h, skips = self.stem(x), []
        for level, blocks in enumerate(self.down):
            h = F.avg_pool2d(h, 2) if level else h
            for block in blocks:
                h = block(h, c)
            skips.append(h)
        for blocks in self.up:
            skip = skips.pop()
            h = torch.cat([F.interpolate(h, scale_factor=2) if h.shape[-1] != skip.shape[-1] else h, skip], 1)
            for block in blocks:
                h = block(h, c)
        return self.out(h)


class ActionConditionedWorldModel(nn.Module):
    """W_phi0 of `eq:world-consequence`."""

    def __init__(self, config: WMConfig | None = None):
        super().__init__()
        self.config = cfg = config or WMConfig()
        V, p = len(cfg.cameras), cfg.patch
        n_pose = cfg.history_poses + cfg.future_poses
        self.register_buffer("pos_mean", torch.zeros(3))
        self.register_buffer("pos_std", torch.ones(3))
        if cfg.arch == "unet":
            c_cond = 4 * cfg.width
            self.cond = nn.Sequential(nn.Linear(n_pose * 10, c_cond), nn.SiLU(), nn.Linear(c_cond, c_cond))
            self.view_emb = nn.Parameter(torch.zeros(V, c_cond))
            if cfg.generative:
                self.time = nn.Sequential(nn.Linear(c_cond, c_cond), nn.SiLU(), nn.Linear(c_cond, c_cond))
            self.unet = _UNet((1 + cfg.history_frames + cfg.frames * cfg.generative) * 3 + 2 * cfg.coords,
                              cfg.frames * 3, cfg.width, cfg.depth, c_cond)
            if cfg.coords:  # where a pixel is, which a convolution alone sees only through the padding
                grid = torch.linspace(-1.0, 1.0, cfg.image_size)
                self.register_buffer("grid", torch.stack(torch.meshgrid(grid, grid, indexing="ij")), persistent=False)
            return
        self.n_patch = V * (cfg.image_size // p) ** 2
        self.patch_in = nn.Linear((1 + cfg.history_frames) * 3 * p * p, cfg.width)
        if cfg.generative:
            self.noisy_in = nn.Linear(cfg.frames * 3 * p * p, cfg.width)
            self.time = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
        self.pose_in = nn.Linear(10, cfg.width)
        self.pos_emb = nn.Parameter(0.02 * torch.randn(self.n_patch + n_pose, cfg.width))
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 4 * cfg.width, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        self.out = nn.Linear(cfg.width, cfg.frames * 3 * p * p)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    @property
    def device(self):
        return self.pos_mean.device

    def frame_times(self) -> list:
        """Seconds after the current observation of the T_w predicted frames."""
        return [(j + 1) / self.config.frame_hz for j in range(self.config.frames)]

    @property
    def noise_dim(self) -> int:
        """Numbers of noise per prediction of a generative model (its T_w frames)."""
        cfg = self.config
        return cfg.frames * len(cfg.cameras) * 3 * cfg.image_size * cfg.image_size

    def freeze(self) -> "ActionConditionedWorldModel":
        """phi^0 stays fixed: no gradients, eval mode."""
        self.requires_grad_(False)
        return self.eval()

    def set_pose_stats(self, poses) -> None:
        """Standardisation of positions from training poses ``[..., 7]`` (stored in checkpoints)."""
        p = torch.as_tensor(np.asarray(poses), dtype=torch.float32).reshape(-1, 7)[:, :3]
        self.pos_mean.copy_(p.mean(0))
        self.pos_std.copy_(p.std(0).clamp_min(1e-3))

    def resize(self, video) -> torch.Tensor:
        """Frames ``[..., 3, H, W]`` on [0, 255] at the model's resolution ``[..., 3, S, S]`` (float)."""
        x = torch.as_tensor(video, device=self.device).float()
        S = self.config.image_size
        if x.shape[-2:] == (S, S):
            return x
        return F.interpolate(x.reshape(-1, 3, *x.shape[-2:]), size=(S, S), mode="bilinear", antialias=True,
                             align_corners=False).reshape(*x.shape[:-2], S, S)

    def _normalise(self, video) -> torch.Tensor:
        return self.resize(video) / 127.5 - 1.0

    @staticmethod
    def _pixels(x) -> torch.Tensor:  # the inverse of _normalise, back on [0, 255]
        return (x + 1.0) * 127.5

    def _to_flow(self, x, current) -> torch.Tensor:  # normalised frames -> the flow's data
        return (x - current) / self.config.change_std if self.config.change_std else x

    def _from_flow(self, u, current) -> torch.Tensor:
        return current + self.config.change_std * u if self.config.change_std else u

    def _frames(self, frames) -> torch.Tensor:
        cfg = self.config
        want = (1 + cfg.history_frames, len(cfg.cameras), 3)
        if getattr(frames, "ndim", 0) != 6 or tuple(frames.shape[1:4]) != want:
            raise ValueError(f"images must be frames [B, {want[0]}, {want[1]}, 3, H, W] on [0, 255] "
                             f"(history then current, views {cfg.cameras}), got {tuple(getattr(frames, 'shape', ()))}")
        return self._normalise(frames)

    def _poses(self, poses, n: int, name: str, B: int) -> torch.Tensor:
        p = torch.as_tensor(poses, device=self.device).float()
        if p.shape != (B, n, 7):
            raise ValueError(f"{name} must be [{B}, {n}, 7] (tool0 position, rotation vector, gripper), "
                             f"got {tuple(p.shape)}")
        if not torch.all(torch.isfinite(p)):
            raise ValueError(f"{name} contains NaN or Inf")
        return torch.cat([(p[..., :3] - self.pos_mean) / self.pos_std, _rotvec_to_6d(p[..., 3:6]), p[..., 6:]], -1)

    def _forward(self, images, poses_history, poses_future, z=None, tau=None) -> torch.Tensor:
        """Normalised predicted (clean) frames ``[B, T_w, V, 3, S, S]`` in [-1, 1]; a generative
        model also takes the noisy future ``z`` (same layout, in the flow's units) at flow time
        ``tau [B]``."""
        cfg = self.config
        x = self._frames(images)
        B, Th, V, C, S, _ = x.shape
        p, n = cfg.patch, cfg.image_size // cfg.patch
        poses = torch.cat([self._poses(poses_history, cfg.history_poses, "poses_history", B),
                           self._poses(poses_future, cfg.future_poses, "poses_future", B)], 1)
        z_in = z
        if cfg.change_std:  # (generative only) EDM's preconditioning for data of unit variance
            t = tau.view(-1, 1, 1, 1, 1, 1)
            scale = (t ** 2 + (1 - t) ** 2).sqrt()
            z_in, c_skip, c_out = z / scale, t / scale ** 2, (1 - t) / scale
        if cfg.arch == "unet":
            c = self.cond(poses.flatten(1))[:, None] + self.view_emb  # [B, V, c_cond]
            if cfg.generative:
                c = c + self.time(_time_embedding(tau, c.shape[-1]))[:, None]
            frames = torch.cat([x] + ([z_in] if cfg.generative else []), 1)  # [B, T, V, 3, S, S]
            h = frames.transpose(1, 2).reshape(B * V, -1, S, S)
            if cfg.coords:
                h = torch.cat([h, self.grid.expand(B * V, -1, -1, -1)], 1)
            out = self.unet(h, c.reshape(B * V, -1))
            out = out.reshape(B, V, cfg.frames, C, S, S).transpose(1, 2)
        else:
            def tokens(frames):  # [B, T, V, C, S, S] -> one token per (view, patch) through time
                return frames.reshape(B, -1, V, C, n, p, n, p).permute(0, 2, 4, 6, 1, 3, 5, 7).reshape(B, V * n * n, -1)

            patch = self.patch_in(tokens(x))
            if cfg.generative:
                patch = patch + self.noisy_in(tokens(z_in)) + self.time(_time_embedding(tau, cfg.width))[:, None]
            h = torch.cat([patch, self.pose_in(poses)], 1) + self.pos_emb
            h = self.norm(self.blocks(h))[:, : self.n_patch]
            out = self.out(h).reshape(B, V, n, n, cfg.frames, C, p, p).permute(0, 4, 1, 5, 2, 6, 3, 7)
            out = out.reshape(B, cfg.frames, V, C, S, S)
        if cfg.change_std:
            return self._from_flow(c_skip * z + c_out * out, x[:, -1:]).clamp(-1.0, 1.0)
        return (x[:, -1:] + out).clamp(-1.0, 1.0)

    def predict(self, images, poses_history, poses_future, generator=None, noise=None) -> torch.Tensor:
        """V^W of `eq:world-consequence`: frames ``[B, T_w, V, 3, S, S]`` on [0, 255] at
        ``frame_times()``, from ``images`` = frames ``[B, 1 + history_frames, V, 3, H, W]`` on
        [0, 255] (oldest first, the current observation last), ``poses_history [B, history_poses,
        7]`` (oldest first, the current pose last) and the commanded ``poses_future [B, frames *
        pose_hz / frame_hz, 7]`` at 1/pose_hz, 2/pose_hz, ... s. A generative model draws its noise
        ``[B, noise_dim]`` with ``generator`` (on the CPU) unless ``noise`` is given; a regression
        model ignores both."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.training):
            if not self.config.generative:
                return self._pixels(self._forward(images, poses_history, poses_future))
            B, cfg = len(images), self.config
            shape = (B, cfg.frames, len(cfg.cameras), 3, cfg.image_size, cfg.image_size)
            noise = (torch.randn(B, self.noise_dim, generator=generator) if noise is None else noise).to(self.device)
            current = self._frames(images)[:, -1:]

            def velocity(z, tau):  # x-prediction, as the WAM's video stream (1 - tau clipped at 0.05)
                x0 = self._forward(images, poses_history, poses_future, z.reshape(shape), tau)
                return (self._to_flow(x0, current).reshape(B, -1) - z) / (1.0 - tau[:, None]).clamp_min(0.05)

            z = unipc.unipc_sample(velocity, noise, unipc.time_grid(cfg.sample_steps))
            return self._pixels(self._from_flow(z.reshape(shape), current).clamp(-1.0, 1.0))

    def loss(self, batch: dict, generator=None) -> torch.Tensor:
        """Squared error of the predicted frames against ``batch["target"] [B, T_w, V, 3, S, S]`` on
        [0, 255], in normalised units, weighted by 1 + change_weight * |target - current frame|;
        ``batch`` also holds ``images``, ``poses_history``, ``poses_future`` as for ``predict``. A
        generative model predicts the clean frames from z_tau = tau x + (1 - tau) eps, tau ~ U(0, 1)
        (the flow-matching loss in x-prediction form, drawn with ``generator``; x the change over
        ``change_std`` where that is set)."""
        return self._loss(batch, generator)[0]

    def _loss(self, batch: dict, generator=None) -> tuple:
        """(``loss``, the normalised predicted frames)."""
        target = self._normalise(batch["target"])
        want = (len(target), self.config.frames, len(self.config.cameras), 3, self.config.image_size, self.config.image_size)
        if target.shape != want:
            raise ValueError(f"target must be [B, {self.config.frames}, V, 3, H, W], got {tuple(batch['target'].shape)}")
        z = tau = None
        current = self._frames(batch["images"])[:, -1:]
        if self.config.generative:
            tau = torch.rand(len(target), generator=generator).to(self.device)
            eps = torch.randn(target.shape, generator=generator).to(self.device)
            u = self._to_flow(target, current)
            z = tau.view(-1, 1, 1, 1, 1, 1) * u + (1 - tau.view(-1, 1, 1, 1, 1, 1)) * eps
        pred = self._forward(batch["images"], batch["poses_history"], batch["poses_future"], z, tau)
        # Pixels that change (the arm, the lid) are few; weighting them keeps the model from
        # learning a sharp static table and a vanishing arm.
        change = (target - current).abs().mean(-3, keepdim=True)
        w = 1.0 + self.config.change_weight * change
        return (w * (pred - target).pow(2)).mean() / w.mean(), pred

    def rollout_loss(self, batches: list, generator=None) -> torch.Tensor:
        """The mean ``loss`` of consecutive calls on the same clips (``batches[k]``: the k-th next
        T_w frames, as ``Chunks.wm_batch(idx, cfg, k * frames)`` gives them), each call after the
        first seeing as its history and current frames the model's own prediction of the call
        before, detached, as a closed-loop rollout feeds them (the pushforward trick): the model
        learns from the inputs its own errors make, without backpropagating through time (not in the
        paper). One batch is ``loss``. A generative model's training prediction is no sample of the
        future, so it is not unrolled."""
        if self.config.generative and len(batches) > 1:
            raise ValueError("rollout_loss unrolls a regression world model only (a generative one's training "
                             "prediction is not a sample of the future)")
        total, context = 0.0, None
        for batch in batches:
            if context is not None:
                batch = {**batch, "images": context}
            loss, pred = self._loss(batch, generator)
            total = total + loss
            context = self.next_frames(batch["images"], self._pixels(pred.detach()))
        return total / len(batches)

    def next_frames(self, frames, video) -> torch.Tensor:
        """The history + current frames ``[B, 1 + history_frames, V, 3, S, S]`` on [0, 255] once
        ``video [B, T, V, 3, H, W]`` has followed ``frames``: the last 1 + history_frames of both."""
        return torch.cat([self.resize(frames), self.resize(video)], 1)[:, -(1 + self.config.history_frames):]
