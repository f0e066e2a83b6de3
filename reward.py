"""Cross-model feedback and temporal credit: rewards, suffix returns, group-relative advantages.

Paper section: Cross-Model Feedback and Temporal Credit (`eq:trajectory_reward` ..
`eq:group-advantage`). A pure module: torch only, no project imports.

Videos are ``[..., T, V, C, H, W]`` on the [0, 255] scale (float or uint8); frames ``[..., V, C, H, W]``.
The reward compares the WAM's imagined video V^C with the world model's consequence V^W of the same
actions: pixel MSE at common timestamps (the two streams run at different frame rates) and matching
resolution, plus, at the final chunk, the distance of V^W's last frame to a goal image.
Rewards, returns and advantages are ``[B, G, N]`` (groups, members, chunks), float32 unless given in
float64: integer rewards are converted, never truncated.
"""
from __future__ import annotations

import math
import numbers

import torch
import torch.nn.functional as F


def _as_float(x, name: str, min_dim: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < min_dim:
        raise ValueError(f"{name} must have at least {min_dim} dims, got shape {tuple(x.shape)}")
    x = x.to(torch.float64 if x.dtype == torch.float64 else torch.float32)
    if not torch.all(torch.isfinite(x)):
        raise ValueError(f"{name} contains NaN or Inf")
    return x


def _as_rewards(x, name: str) -> torch.Tensor:
    x = _as_float(x, name, 3)
    if x.ndim != 3:
        raise ValueError(f"{name} must be [B, G, N], got {tuple(x.shape)}")
    return x


def _check_number(name: str, x) -> None:
    # Range checks alone let NaN through wherever they are written as `x < lo`.
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(x).__name__}")
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")


def pixel_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """D(F, F') = ||F - F'||^2 / P over the last four dims (V, C, H, W), P = V*C*H*W compared
    values (`eq:trajectory_reward`, `eq:goal_reward`); shapes must match exactly."""
    a, b = _as_float(a, "a", 4), _as_float(b, "b", 4)
    if a.shape != b.shape:
        raise ValueError(f"a {tuple(a.shape)} and b {tuple(b.shape)} must have the same shape")
    return (a - b).pow(2).mean(dim=(-4, -3, -2, -1))


def common_frames(video: torch.Tensor, num_frames: int) -> torch.Tensor:
    """The frames of ``video [..., T, V, C, H, W]`` nearest to ``num_frames`` evenly spaced
    timestamps from its first to its last frame, so that two clips spanning the same interval at
    different frame rates are compared at the same moments (`eq:trajectory_reward`)."""
    video = _as_float(video, "video", 5)
    if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames must be an int >= 1, got {num_frames!r}")
    T = video.shape[-5]
    idx = torch.linspace(0, T - 1, num_frames, dtype=torch.float64).round().long()
    return video.index_select(-5, idx.to(video.device))


def _same_resolution(a: torch.Tensor, b: torch.Tensor):
    """Resize both to the smaller (H, W) with one bilinear, antialiased resize (the identity for
    the one already there): the identical preprocessing of both operands."""
    h, w = min(a.shape[-2], b.shape[-2]), min(a.shape[-1], b.shape[-1])

    def resize(x):
        if x.shape[-2:] == (h, w):
            return x
        flat = x.reshape(-1, *x.shape[-3:])
        out = F.interpolate(flat, size=(h, w), mode="bilinear", antialias=True, align_corners=False)
        return out.reshape(*x.shape[:-2], h, w)

    return resize(a), resize(b)


def trajectory_reward(video_c: torch.Tensor, video_w: torch.Tensor, num_frames: int) -> torch.Tensor:
    """`eq:trajectory_reward`: r_traj = -(1/H_v) sum_t D(V^C_t, V^W_t) over ``num_frames`` = H_v
    common timestamps, ``[...]``. The clips may differ in length and resolution (both must span the
    same time interval); views are compared one to one, so V, C and the leading dims must agree."""
    video_c, video_w = _as_float(video_c, "video_c", 5), _as_float(video_w, "video_w", 5)
    if video_c.shape[:-5] != video_w.shape[:-5] or video_c.shape[-4:-2] != video_w.shape[-4:-2]:
        raise ValueError(f"video_c {tuple(video_c.shape)} and video_w {tuple(video_w.shape)} must agree in "
                         "leading dims, views and channels ([..., T, V, C, H, W])")
    fc, fw = _same_resolution(common_frames(video_c, num_frames), common_frames(video_w, num_frames))
    return -pixel_mse(fc, fw).mean(-1)


def goal_reward(final_frame: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """`eq:goal_reward`: r_goal = -D(V^W_final, I_g*) with the same resize as the trajectory term.
    ``final_frame [..., V, C, H, W]``; ``goal`` either ``[V, C, H, W]`` (one goal for all) or with
    the same leading dims as ``final_frame``."""
    final_frame, goal = _as_float(final_frame, "final_frame", 4), _as_float(goal, "goal", 4)
    if goal.ndim == 4 and final_frame.ndim > 4:
        goal = goal.expand(*final_frame.shape[:-4], *goal.shape)
    if goal.shape[:-2] != final_frame.shape[:-2]:
        raise ValueError(f"goal {tuple(goal.shape)} does not match final_frame {tuple(final_frame.shape)} "
                         "(expected [V, C, H, W] or [..., V, C, H, W] with the same leading dims)")
    return -pixel_mse(*_same_resolution(final_frame, goal))


def combined_reward(r_traj: torch.Tensor, r_goal: torch.Tensor, lam_traj: float, lam_goal: float) -> torch.Tensor:
    """`eq:combined_reward`: r_k = lam_traj r_traj_k + lam_goal r_goal [k = N - 1], ``[B, G, N]``.

    ``r_traj`` is ``[B, G, N]``; ``r_goal`` is ``[B, G]`` (the goal reward of the final chunk) or
    ``[B, G, N]``, of which only the last chunk is used: the goal term is zero at earlier chunks.
    """
    r_traj, r_goal = _as_rewards(r_traj, "r_traj"), _as_float(r_goal, "r_goal", 2)
    if r_goal.shape == r_traj.shape:
        r_goal = r_goal[..., -1]
    if r_goal.shape != r_traj.shape[:2]:
        raise ValueError(f"r_goal must be [B, G] or [B, G, N] matching r_traj {tuple(r_traj.shape)}, "
                         f"got {tuple(r_goal.shape)}")
    _check_number("lam_traj", lam_traj)
    _check_number("lam_goal", lam_goal)
    if lam_traj < 0 or lam_goal < 0:
        raise ValueError(f"lam_traj and lam_goal must be >= 0, got {lam_traj}, {lam_goal}")
    r = lam_traj * r_traj.clone()
    r[..., -1] += lam_goal * r_goal
    return r


def disagreement(video_w: torch.Tensor, others: list) -> torch.Tensor:
    """Not in the paper: how far other world models' consequences of the same actions, from the
    same history, lie from W's, the mean over them of D per frame, ``[...]`` for clips
    ``[..., T, V, C, H, W]``. Where models trained alike part, at least one is wrong, so
    subtracting it from the reward keeps the policy where the model can be trusted."""
    video_w = _as_float(video_w, "video_w", 5)
    if not others:
        raise ValueError("disagreement needs at least one other world model's clip")
    return torch.stack([pixel_mse(video_w, _as_float(o, "other", 5)).mean(-1) for o in others]).mean(0)


def suffix_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """`eq:suffix-return`: R_k = sum_{j >= k} gamma^(j - k) r_j along the last (chunk) dim, ``[B, G, N]``."""
    rewards = _as_rewards(rewards, "rewards")
    _check_number("gamma", gamma)
    if not 0 <= gamma <= 1:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
    out = torch.empty_like(rewards)
    acc = torch.zeros_like(rewards[..., 0])
    for k in range(rewards.shape[-1] - 1, -1, -1):
        acc = rewards[..., k] + gamma * acc
        out[..., k] = acc
    return out


def group_advantages(returns: torch.Tensor, delta: float = 1e-6, scale: str = "group") -> torch.Tensor:
    """`eq:group-advantage`: A = (R - mu_{b,k}) / (s_{b,k} + delta), mean and population std over
    the G members of group b at chunk k, ``[B, G, N]``. A group whose G returns are equal gets
    exactly zero advantage. ``scale="batch"`` (not in the paper) divides by one std per chunk, that
    of R - mu_{b,k} over all B groups: a group whose members barely differ, where a learned
    model's ranking is mostly its own noise, then gets small advantages instead of unit ones."""
    returns = _as_rewards(returns, "returns")
    _check_number("delta", delta)
    if not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta!r}")
    if scale not in ("group", "batch"):
        raise ValueError(f"scale must be 'group' or 'batch', got {scale!r}")
    dev = returns - returns.mean(1, keepdim=True)
    if scale == "group":
        s = returns.std(1, unbiased=False, keepdim=True)
    else:
        s = dev.pow(2).mean((0, 1), keepdim=True).sqrt()
    adv = dev / (s + delta)
    flat = returns.amax(1, keepdim=True) == returns.amin(1, keepdim=True)
    return torch.where(flat, torch.zeros((), dtype=adv.dtype), adv)
