"""Closed-loop cross-model rollouts: the WAM proposes, the frozen world model disposes.

Paper section: Closed-Loop Cross-Model Rollout (T_a, Ext_obs `eq:model-transition`, shared resets
`eq:shared-reset`; Alg. 1 lines 2-10). Every chunk is one batched WAM sample for all B*G members
and one batched world-model call (S of them with ``samples``); the imagined video V^C is only ever
a reward target, the next observation always comes from the consequence video V^W.

Time inside a chunk (of H_a control steps at the WAM's ``control_hz``): the WAM's H_v imagined
frames lie at ``wam.video_times()`` control steps, the world model's T_w frames at
``world_model.frame_times()`` seconds; both clips end at the chunk's end, and the trajectory reward
compares V^C with the part of V^W that spans the same interval (``reward.common_frames`` then picks
the common moments).

The world model is the learned ``ActionConditionedWorldModel`` or ``SimulatorWorldModel``, the
simulator itself as an oracle: both keep a history per member (``predict`` a chunk's consequence,
then ``advance``), so rewards, Ext_obs, advantages and FPO never know which one they got.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

import fpo
import reward
import ur5
from wam import FLOW_SHIFT, UNIPC_STEPS, Condition, WAMConfig, resize_frames, video_frames
from world_model import WMConfig

FURTHER_DRAWS = 0x9E3779B97F4A7C15  # mixed into a rollout's seed for the further consequences of ``samples``


@dataclass
class Reset:
    """One reset state of D_reset: camera images uint8 ``[V, H, W, 3]``, the instruction g, the goal
    image I_g* uint8 ``[V, H, W, 3]``, the ``tool0`` pose + gripper ``[7]`` the arm starts at, and
    the simulator seed that recreates the state, where there is one."""

    images: np.ndarray
    instruction: str
    goal: np.ndarray
    pose: np.ndarray
    seed: int | None = None


def resets_from(episodes: list) -> list:
    """D_reset from demonstrations: the initial observation of each, its instruction, and its final
    frame as the goal image I_g* (a predefined visual goal for that reset)."""
    return [Reset(ep["images"][0], str(ep["instruction"]), ep["images"][-1], np.append(ep["tcp"][0], ep["gripper"][0]),
                  ep.get("seed")) for ep in episodes]


def wam_policy(wam, seed: int, num_steps: int = UNIPC_STEPS, shift: float = FLOW_SHIFT):
    """The WAM as a policy factory for ``ur5.collect``: episode i samples each chunk from the
    camera images with noise seeded ``seed + i`` (its own executions, e.g. world-model data)."""
    def make(env, rng, i):
        g = torch.Generator().manual_seed(seed + i)
        return lambda obs: wam.sample(obs.images[None], env.instruction, generator=g, num_steps=num_steps,
                                      shift=shift)[2][0].cpu().double().numpy()

    return make


def expert_episodes(task: str, count: int, first_seed: int, image_size: int, cameras) -> list:
    """The scripted expert from simulator seeds first_seed.. (privileged: the simulator only), so that
    ``resets_from`` gives reset states with the expert's final frame as their goal image."""
    env = ur5.UR5Sim(task, image_size=image_size, cameras=cameras)
    return [ur5.record_episode(env, ur5.expert_policy(env), seed=s) for s in range(first_seed, first_seed + count)]


@torch.no_grad()
def model_goals(world_model, episodes: list, control_hz: float, generator=None) -> list:
    """Goal images the world model imagines itself: its closed-loop prediction of each episode's own
    actions from the episode's first frame, the last frame uint8 ``[V, S, S, 3]``. A goal term
    against these carries the model's errors on both sides (``eq:goal_reward``)."""
    goals = []
    for ep in episodes:
        history = WorldModelHistory(world_model, ep["images"][:1], np.append(ep["tcp"][0], ep["gripper"][0])[None],
                                    control_hz, generator)
        for chunk in torch.as_tensor(ep["actions"]).split(ur5.CHUNK):
            video, future = history.predict(chunk[None])
            history.advance(video, future)
        goals.append(ext_obs(video)[0])
    return goals


@dataclass
class Rollout:
    """What Alg. 1 stores for the update, indexed [B, G, N, ...] (groups, members, chunks).

    ``z`` the sampled endpoints, ``cond`` their conditions (rows in (b, g, k) order, like
    ``z.reshape(-1, D_z)``), ``probe_tau [B*G*N, Q]`` and ``probe_eps [B*G*N, Q, D_z]`` the fixed
    FPO probes (Alg. 1 line 8), ``actions`` physical, ``observations`` the WAM's input images
    uint8 ``[B, G, N, V, H, W, 3]``, ``video_c`` / ``video_w`` the imagined and consequence clips
    (uint8, ``[B, G, N, T, V, 3, H, W]``), rewards ``[B, G, N]`` (``r_goal`` ``[B, G]``, final chunk;
    ``disagreement [B, G, N]`` with critics, already subtracted in ``rewards``).
    """

    z: torch.Tensor
    cond: Condition
    probe_tau: torch.Tensor
    probe_eps: torch.Tensor
    actions: torch.Tensor
    observations: np.ndarray
    video_c: torch.Tensor
    video_w: torch.Tensor
    r_traj: torch.Tensor
    r_goal: torch.Tensor
    rewards: torch.Tensor
    sim_success: torch.Tensor | None = None
    disagreement: torch.Tensor | None = None


def resample_poses(knots, src_hz: float, dst_hz: float, num: int) -> np.ndarray:
    """Poses ``[..., K + 1, 7]`` (position, rotation vector, gripper) at t = k / src_hz, k = 0..K,
    to ``num`` poses at t = j / dst_hz, j = 1..num: linear in position and gripper, slerp in
    rotation; times past the last knot hold it."""
    knots = np.asarray(knots, dtype=np.float64)
    if knots.ndim < 2 or knots.shape[-1] != 7 or knots.shape[-2] < 2:
        raise ValueError(f"knots must be [..., K + 1 >= 2, 7], got {knots.shape}")
    K = knots.shape[-2] - 1
    t = np.arange(1, num + 1) / dst_hz * src_hz  # in knot units
    seg = np.minimum(np.floor(t + 1e-9).astype(int), K - 1)
    u = np.clip(t - seg, 0.0, 1.0)[:, None]
    a, b = knots[..., seg, :], knots[..., seg + 1, :]
    out = a + u * (b - a)
    Ra, Rb = ur5.rotvec_to_matrix(a[..., 3:6]), ur5.rotvec_to_matrix(b[..., 3:6])
    rel = ur5.matrix_to_rotvec(np.swapaxes(Ra, -1, -2) @ Rb)
    out[..., 3:6] = ur5.matrix_to_rotvec(Ra @ ur5.rotvec_to_matrix(u * rel))
    return out


def T_a(actions, start_pose, control_hz: float, pose_hz: float) -> torch.Tensor:
    """T_a of `eq:world-consequence`: the WAM's physical joint-target chunk ``[B, H_a, 7]`` (the
    decoder already restored the scale) to the world model's control interface, ``tool0`` pose +
    gripper ``[B, H_a * pose_hz / control_hz, 7]`` at ``pose_hz``. Target k is reached at
    k / control_hz; ``start_pose [B, 7]`` is the commanded pose at the chunk's start."""
    acts = torch.as_tensor(actions)
    a = acts.detach().cpu().double().numpy()
    start = np.asarray(torch.as_tensor(start_pose).detach().cpu().double())
    if a.ndim != 3 or a.shape[-1] != 7 or start.shape != (a.shape[0], 7):
        raise ValueError(f"actions must be [B, H_a, 7] and start_pose [B, 7], got {a.shape} and {start.shape}")
    num = a.shape[1] * pose_hz / control_hz
    if num % 1:
        raise ValueError(f"H_a * pose_hz / control_hz must be an integer, got {num}")
    targets = np.concatenate([ur5.tcp_pose(a[..., :6]), a[..., 6:]], -1)
    poses = resample_poses(np.concatenate([start[:, None], targets], 1), control_hz, pose_hz, int(num))
    return torch.as_tensor(poses, dtype=torch.float32, device=acts.device)


def episode_poses(ep: dict, control_hz: float, pose_hz: float) -> np.ndarray:
    """The commanded tool0 pose + gripper of a recorded episode at ``pose_hz`` from t = 0,
    ``[1 + T * pose_hz / control_hz, 7]``: T_a applied to the whole episode, so the world model
    trains on exactly what the rollout feeds it."""
    start = np.append(ep["tcp"][0], ep["gripper"][0])
    stream = T_a(torch.as_tensor(ep["actions"][None]), torch.as_tensor(start[None]), control_hz, pose_hz)
    return np.concatenate([start[None], stream[0].double().numpy()])


class Chunks:
    """Every (episode, t) training example of a set of episodes, frames stored once at the world
    model's size; actions at the WAM's ``control_hz``, poses resampled to the world model's ``pose_hz``."""

    def __init__(self, episodes: list, wam_cfg: WAMConfig, wm_cfg: WMConfig):
        size, control_hz, pose_hz = wm_cfg.image_size, wam_cfg.control_hz, wm_cfg.pose_hz
        self.chunk, self.rate = wam_cfg.chunk, int(pose_hz / control_hz)
        self.frames = torch.cat([video_frames(ep["images"], size) for ep in episodes])
        self.actions = torch.as_tensor(np.concatenate([ep["actions"] for ep in episodes]), dtype=torch.float32)
        self.poses = torch.as_tensor(np.concatenate([episode_poses(ep, control_hz, pose_hz) for ep in episodes]),
                                     dtype=torch.float32)
        lengths = [len(ep["actions"]) for ep in episodes]
        f0, a0 = np.cumsum([0] + [n + 1 for n in lengths])[:-1], np.cumsum([0] + lengths)[:-1]
        p0 = np.cumsum([0] + [n * self.rate + 1 for n in lengths])[:-1]
        self.instructions = [ep["instruction"] for ep in episodes]
        ep_of = np.repeat(np.arange(len(episodes)), lengths)
        t = np.concatenate([np.arange(n) for n in lengths])
        self.index = {"ep": ep_of, "t": t, "T": np.array(lengths)[ep_of], "f0": f0[ep_of], "a0": a0[ep_of],
                      "p0": p0[ep_of]}

    def __len__(self):
        return len(self.index["t"])

    def _rows(self, idx, offsets, lo, hi, base):
        ix = self.index
        t = ix["t"][idx][:, None] + np.asarray(offsets)[None]
        return torch.as_tensor(ix[base][idx][:, None] + np.clip(t, lo, hi(ix["T"][idx])[:, None]))

    def wam_batch(self, idx, video_times: list) -> dict:
        """The conditioning frame, the frames ``video_times`` control steps later (the WAM's
        ``video_times()``) and the next H_a actions; past an episode's end its last frame and
        action hold."""
        fr = self._rows(idx, [0] + list(video_times), 0, lambda T: T, "f0")
        ac = self._rows(idx, range(self.chunk), 0, lambda T: T - 1, "a0")
        return {"video": self.frames[fr].float(), "actions": self.actions[ac],
                "instructions": [self.instructions[e] for e in self.index["ep"][idx]]}

    def wm_batch(self, idx, cfg: WMConfig, offset: int = 0) -> dict:
        """History + current frame, pose history and future poses, and the next T_w frames, from
        ``offset`` control steps after each example's t (``rollout_loss``'s later calls); past an
        episode's end its last frame and pose hold."""
        r, ix = self.rate, self.index
        frames = self._rows(idx, range(offset - cfg.history_frames, offset + 1), 0, lambda T: T, "f0")
        target = self._rows(idx, range(offset + 1, offset + cfg.frames + 1), 0, lambda T: T, "f0")
        t_p, end = ((ix["t"][idx] + offset) * r)[:, None], (ix["T"][idx] * r)[:, None]
        ph = torch.as_tensor(ix["p0"][idx][:, None] + np.clip(t_p + np.arange(1 - cfg.history_poses, 1), 0, end))
        pf = torch.as_tensor(ix["p0"][idx][:, None] + np.minimum(t_p + np.arange(1, cfg.future_poses + 1), end))
        return {"images": self.frames[frames].float(), "poses_history": self.poses[ph], "poses_future": self.poses[pf],
                "target": self.frames[target].float()}


def ext_obs(video_w: torch.Tensor) -> np.ndarray:
    """Ext_obs of `eq:model-transition`: the latest multi-view frame of the consequence video
    ``[B, T, V, 3, H, W]`` as the next observation, uint8 ``[B, V, H, W, 3]``."""
    if not isinstance(video_w, torch.Tensor) or video_w.ndim != 6 or video_w.shape[3] != 3:
        raise ValueError(f"video_w must be a tensor [B, T, V, 3, H, W], got {tuple(getattr(video_w, 'shape', ()))}")
    last = video_w[:, -1].detach().round().clamp(0, 255).to(torch.uint8)
    return last.permute(0, 1, 3, 4, 2).cpu().numpy()


def as_video(images: np.ndarray) -> torch.Tensor:
    """uint8 ``[B, V, H, W, 3]`` to one-frame float video ``[B, 1, V, 3, H, W]``."""
    return torch.as_tensor(images).permute(0, 1, 4, 2, 3)[:, None].float()


class Members(NamedTuple):
    """The members one history holds: ``rows`` of ``total`` (a process of parallel.py holds a block),
    and ``share`` consecutive members drawing one noise (a group's G with ``share_noise``; see ``draw``)."""
    rows: slice
    total: int
    share: int = 1


class WorldModelHistory:
    """The world model's side of M trajectories: the image and pose histories that it keeps within
    a rollout (the paper omits them "for brevity"), advanced after every chunk.

    Starts from observations uint8 ``[M, V, H, W, 3]`` and ``tool0`` pose + gripper ``[M, 7]``
    (no history yet: both repeated). ``predict(actions)`` is V^W = W(o, T_a(a)) of
    `eq:world-consequence` without changing the history; ``advance(video, poses)`` then appends
    frames (the prediction in a rollout, what a camera saw on a real robot) and the commanded poses.
    """

    def __init__(self, world_model, images: np.ndarray, poses, control_hz: float, generator=None,
                 members: Members | None = None):
        cfg = world_model.config
        self.world_model, self.control_hz, self.generator = world_model, control_hz, generator
        self.members = members or Members(slice(None), len(images))
        self.frames = world_model.resize(as_video(images)).expand(-1, 1 + cfg.history_frames, -1, -1, -1, -1)
        self.poses = torch.as_tensor(poses, dtype=torch.float32, device=world_model.device)[:, None].expand(
            -1, cfg.history_poses, -1)

    def predict(self, actions):
        """(V^W ``[M, T_w, V, 3, S, S]``, the commanded future poses ``[M, T_w * pose_hz / frame_hz, 7]``)."""
        future = T_a(actions, self.poses[:, -1], self.control_hz, self.world_model.config.pose_hz)
        return self.consequence(future), future

    def consequence(self, future, generator=None) -> torch.Tensor:
        """V^W of the commanded ``future`` poses from this history; a generative model draws from
        ``generator`` if given (a further sample of the same chunk), else from the history's own."""
        m = self.members
        noise = draw(self.generator if generator is None else generator, m.rows, m.total, self.world_model.noise_dim,
                     m.share) if self.world_model.config.generative else None
        return self.world_model.predict(self.frames, self.poses, future, noise=noise)

    def advance(self, video: torch.Tensor, future_poses: torch.Tensor) -> None:
        self.frames = self.world_model.next_frames(self.frames, video)
        self.poses = torch.cat([self.poses, future_poses], 1)[:, -self.world_model.config.history_poses:]


class SimulatorWorldModel:
    """The simulator as a perfect world model (the oracle of ``train.py --world-model sim``): the
    consequence V^W of a chunk is what UR5Sim does with its joint targets (its own limits applied),
    one frame per control step as the learned model predicts them, resized to ``size`` like the
    learned model's frames. Reset states are recreated from ``Reset.seed``; one simulator and one
    renderer serve every member, each member's state restored before its chunk."""

    def __init__(self, task: str, size: int, cameras, image_size: int, chunk: int, control_hz: float):
        self.sim = ur5.UR5Sim(task, image_size=image_size, cameras=cameras, control_hz=control_hz)
        self.size, self.chunk, self.control_hz = size, chunk, control_hz

    def frame_times(self) -> list:
        return [(j + 1) / self.control_hz for j in range(self.chunk)]

    def resize(self, video) -> torch.Tensor:
        return resize_frames(torch.as_tensor(video), self.size)


class SimulatorHistory:
    """``WorldModelHistory``'s interface over simulator states: member m's state is restored, its
    chunk stepped row by row and rendered; ``advance`` keeps the states that ``predict`` reached."""

    def __init__(self, oracle: SimulatorWorldModel, resets, group_size: int):
        if any(r.seed is None for r in resets):
            raise ValueError("the simulator as world model needs resets with a simulator seed (Reset.seed)")
        sim, self.oracle = oracle.sim, oracle
        self.states = []
        for r in resets:
            sim.reset(r.seed)
            self.states += [sim.get_state()] * group_size
        self.frames = oracle.resize(as_video(np.repeat(np.stack([r.images for r in resets]), group_size, 0)))
        self.success = torch.zeros(len(self.states), dtype=torch.bool)
        self._next = None

    def predict(self, actions):
        sim, rows = self.oracle.sim, actions.detach().cpu().double().numpy()
        if rows.shape[1] != self.oracle.chunk:
            raise ValueError(f"actions must be [M, {self.oracle.chunk}, 7], got {tuple(rows.shape)}")
        frames, states, success = [], [], self.success.clone()
        for m, chunk in enumerate(rows):
            sim.set_state(self.states[m])
            for row in chunk:
                frames.append(sim.step(row[None]).images)
                success[m] |= sim.success()
            states.append(sim.get_state())
        self._next = states, success
        video = self.oracle.resize(as_video(np.stack(frames))[:, 0]).reshape(len(rows), len(rows[0]), *self.frames.shape[2:])
        return video.to(actions.device), None

    def advance(self, video, future_poses) -> None:
        self.states, self.success = self._next
        self.frames = video[:, -1:]


def draw(generator, rows: slice, total: int, dim: int, share: int = 1) -> torch.Tensor:
    """Standard normal noise ``[rows, dim]`` cut from one draw for ``total`` members, one row for each
    run of ``share`` consecutive members (a group's G, for noise shared within a group): a member's
    noise is the same whichever process holds it (parallel.py)."""
    return torch.randn(total // share, dim, generator=generator).repeat_interleave(share, 0)[rows]


def mean_over(videos: list, term) -> torch.Tensor:
    """A reward term averaged over a chunk's sampled consequences (one: the term itself, exactly)."""
    return torch.stack([term(v) for v in videos]).mean(0)


def start_history(world_model, resets, group_size: int, control_hz: float, generator=None,
                  members: Members | None = None):
    """The world model's side of B * G members sharing each reset (`eq:shared-reset`); a generative
    world model samples with ``generator`` for ``members`` (default all, each its own noise)."""
    if isinstance(world_model, SimulatorWorldModel):
        return SimulatorHistory(world_model, resets, group_size)
    return WorldModelHistory(world_model, np.repeat(np.stack([r.images for r in resets]), group_size, 0),
                             np.repeat(np.stack([r.pose for r in resets]), group_size, 0), control_hz, generator,
                             members)


def consequence_start(wam, world_model) -> int:
    """Index of V^W's first frame inside V^C's time span (both clips end at the chunk's end)."""
    t_c = [k / wam.config.control_hz for k in wam.video_times()]
    t_w = world_model.frame_times()
    if abs(t_c[-1] - t_w[-1]) > 1e-6:
        raise ValueError(f"the WAM's clip ends at {t_c[-1]} s but the world model's at {t_w[-1]} s")
    return next(j for j, t in enumerate(t_w) if t >= t_c[0] - 1e-6)


@torch.no_grad()
def cross_model_rollout(wam, world_model, resets, group_size: int, num_chunks: int, *, generator=None,
                        num_steps: int = UNIPC_STEPS, shift: float = FLOW_SHIFT, num_probes: int = 4,
                        lam_traj: float = 1.0, lam_goal: float = 1.0, part: range | None = None,
                        critics: tuple = (), lam_unc: float = 0.0, share_noise: bool = False,
                        samples: int = 1, on_chunk=None) -> Rollout:
    """Alg. 1 lines 2-10 for B = len(resets) groups of G = ``group_size`` members sharing each reset
    (`eq:shared-reset`), N = ``num_chunks`` chunks: sample (V^C, a, z) with UniPC, predict
    V^W = W(o, T_a(a)), reward, and continue from o' = Ext_obs(V^W) (`eq:model-transition`).

    ``part``: the groups to roll out (default all; a process of parallel.py rolls out its block).
    The noise of all B * G members is drawn in the same order either way and each part keeps its
    rows, so a group's rollout does not depend on how the groups are split.

    ``critics``: other (deterministic) world models with W's frames and history; each chunk's
    reward loses ``lam_unc`` times their ``reward.disagreement`` with V^W, predicted from W's
    history (``disagreement [B, G, N]`` in the result). Not in the paper.

    ``share_noise``: a generative W samples each chunk of a group's G members from one noise, so that
    the consequences within a group differ by the members' actions alone, not by W's draws (common
    random numbers for the group-relative advantage). Not in the paper.

    ``samples``: a generative W predicts each chunk S = ``samples`` times from the same history; the
    chunk's reward terms and the critics' disagreement are averaged over the S consequences, and the
    first is V^W (the next observation). The further draws come from a generator of their own, seeded
    from ``generator``'s seed (and are shared within a group as the first is, with ``share_noise``),
    so that the rollout itself is the one S = 1 gives and only its rewards differ. Not in the paper.

    ``on_chunk(n)``, if given, is called after each of the N chunks (progress output of long rollouts)."""
    if not resets or group_size < 1 or num_chunks < 1:
        raise ValueError("need at least one reset, group_size >= 1 and num_chunks >= 1")
    if critics and (isinstance(world_model, SimulatorWorldModel) or not all(
            world_model.config.accepts_critic(c.config) for c in critics)):
        raise ValueError("critics must be regression world models with the learned W's frames, cameras and history")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    draws = not isinstance(world_model, SimulatorWorldModel) and world_model.config.generative
    if (share_noise or samples > 1) and not draws:
        raise ValueError("share_noise and samples > 1 need a generative world model (a regression model or the "
                         "simulator draws none)")
    part = range(len(resets)) if part is None else part
    G, N, M_all = group_size, num_chunks, len(resets) * group_size
    resets, rows = [resets[b] for b in part], slice(part.start * G, part.stop * G)
    B = len(resets)
    M = B * G
    start = consequence_start(wam, world_model)
    instructions = [r.instruction for r in resets for _ in range(G)]
    goal = world_model.resize(as_video(np.stack([r.goal for r in resets]))[:, 0]).repeat_interleave(G, 0)
    history = start_history(world_model, resets, G, wam.config.control_hz, generator,
                            Members(rows, M_all, G if share_noise else 1))
    further = None if generator is None else torch.Generator().manual_seed(generator.initial_seed() ^ FURTHER_DRAWS)
    obs = ext_obs(history.frames)  # the model world runs at the world model's resolution from the start
    out = {k: [] for k in ("z", "latent", "words", "actions", "obs", "video_c", "video_w", "r_traj", "unc")}
    for _ in range(N):
        cond = wam.condition(obs, instructions)
        z = wam.sample_latent(cond, num_steps=num_steps, shift=shift, noise=draw(generator, rows, M_all, wam.dim))
        video_c, actions = wam.decode(z)
        video_w, future_poses = history.predict(actions)
        videos = [video_w] + [history.consequence(future_poses, further) for _ in range(samples - 1)]
        out["r_traj"].append(mean_over(videos, lambda v: reward.trajectory_reward(video_c[:, 1:], v[:, start:],
                                                                                  wam.config.future_frames)))
        if critics:
            seen = [c.predict(history.frames, history.poses, future_poses) for c in critics]
            out["unc"].append(mean_over(videos, lambda v: reward.disagreement(v, seen)))
        for k, v in (("z", z), ("latent", cond.latent), ("words", cond.words), ("actions", actions), ("obs", obs),
                     ("video_c", video_c.round().to(torch.uint8)), ("video_w", video_w.round().to(torch.uint8))):
            out[k].append(v)
        obs = ext_obs(video_w)  # V^W, never V^C, becomes the next observation
        history.advance(video_w, future_poses)
        if on_chunk is not None:
            on_chunk(len(out["z"]))
    r_traj = torch.stack(out["r_traj"], 1).reshape(B, G, N)
    r_goal = mean_over(videos, lambda v: reward.goal_reward(v[:, -1], goal)).reshape(B, G)  # the last chunk's S
    rewards = reward.combined_reward(r_traj, r_goal, lam_traj, lam_goal)
    unc = torch.stack(out["unc"], 1).reshape(B, G, N) if critics else None
    rewards = rewards if unc is None else rewards - lam_unc * unc

    def grid(key):  # per-chunk lists of [M, ...] -> [B, G, N, ...]
        return torch.stack(out[key], 1).reshape(B, G, N, *out[key][0].shape[1:])

    z = grid("z")
    probe_tau, probe_eps = fpo.sample_probes(M_all * N, num_probes, wam.dim, generator=generator)
    probe_tau, probe_eps = probe_tau[rows.start * N: rows.stop * N], probe_eps[rows.start * N: rows.stop * N]
    cond = Condition(grid("latent").reshape(M * N, -1), grid("words").reshape(M * N, -1))
    observations = np.stack(out["obs"], 1).reshape(B, G, N, *obs.shape[1:])
    return Rollout(z=z, cond=cond, probe_tau=probe_tau.to(z.device), probe_eps=probe_eps.to(z.device),
                   actions=grid("actions"), observations=observations, video_c=grid("video_c"),
                   video_w=grid("video_w"), r_traj=r_traj, r_goal=r_goal, rewards=rewards,
                   sim_success=history.success.reshape(B, G) if isinstance(history, SimulatorHistory) else None,
                   disagreement=unc)
