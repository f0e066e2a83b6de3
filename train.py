"""Alg. 1 and everything around it: demonstrations, SFT, the world model, RL, evaluation, the CLI.

Paper sections: Experimental Setup (demonstrations, 4:1 split, lowest-validation-loss checkpoint),
Closed-loop post-training (Alg. 1: rollouts, `eq:suffix-return`, `eq:group-advantage`, FPO on the
action head with `eq:clipped_fpo`), and the evaluation protocol (success, time, control steps).

    python train.py --tiny                  # the two-minute smoke run on a CPU
    python train.py [--task laptop]         # the full run with the paper's RL defaults
    python train.py eval --checkpoint CKPT --episodes 50 --first-seed 1000000

Seeds: demonstrations use simulator seeds DEMO_SEED + i, the world model's play data PLAY_SEED + i,
evaluation EVAL_SEED + i by default; the three ranges never overlap, so evaluation is held out.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch
import torch.nn.functional as F

import fpo
import reward
import rollout
import unipc
import ur5
from wam import VOCAB, Condition, WAMConfig, WorldActionModel, to_latent_frames, tokenize
from world_model import ActionConditionedWorldModel, WMConfig

PAPER_DEMOS = {"laptop": 40, "duck": 200, "pusht": 150, "cup": 100}
DEMO_SEED, PLAY_SEED, EVAL_SEED = 0, 100_000, 1_000_000


def _f(default, help):
    return field(default=default, metadata={"help": help})


@dataclass
class Config:
    """Every hyperparameter of a run; each is the command-line flag of the same name."""

    task: str = _f("laptop", "task: laptop, duck, pusht or cup")
    out: str = _f("", "run directory (default runs/<task>, runs/tiny for --tiny)")
    seed: int = _f(0, "training seed (model init, sampling noise, minibatches)")
    # data
    demos: int = _f(0, "expert demonstrations (0: the paper's count for the task: 40/200/150/100)")
    play_episodes: int = _f(160, "world-model play episodes (perturbed-expert and random actions)")
    image_size: int = _f(64, "camera image size of the simulator")
    cameras: str = _f("front", "camera views the models see, comma-separated (UR5Sim: front, wrist, side)")
    # the world-action model and SFT
    latent_size: int = _f(32, "WAM video latent resolution (normalised pixels)")
    wam_width: int = _f(128, "WAM video trunk width")
    wam_depth: int = _f(4, "WAM video trunk blocks")
    head_width: int = _f(96, "WAM action head width")
    head_depth: int = _f(2, "WAM action head blocks")
    sft_steps: int = _f(2000, "SFT steps")
    sft_batch: int = _f(32, "SFT batch size")
    sft_lr: float = _f(3e-4, "SFT learning rate (AdamW, cosine decay)")
    val_every: int = _f(250, "steps between validation losses (checkpoint selection)")
    snapshot_every: int = _f(500, "SFT steps between kept snapshots sft_step<k>.pt (for Q1; 0: none)")
    # the world model
    wm_width: int = _f(128, "world model width")
    wm_depth: int = _f(4, "world model blocks")
    wm_steps: int = _f(5000, "world model training steps")
    wm_batch: int = _f(32, "world model batch size")
    wm_lr: float = _f(3e-4, "world model learning rate")
    classifier_steps: int = _f(1500, "training steps of the success classifier of the experiments")
    # RL (Alg. 1), the paper's defaults
    iterations: int = _f(16, "RL iterations (rollout + update)")
    groups: int = _f(8, "B: groups (reset states) per iteration")
    group_size: int = _f(16, "G: trajectories per group")
    chunks: int = _f(5, "N: chunks per trajectory")
    gamma: float = _f(0.95, "discount of the suffix return")
    probes: int = _f(4, "Q: FPO time-noise probes per chunk")
    clip_eps: float = _f(0.2, "FPO clip epsilon")
    epochs: int = _f(2, "E: passes over the stored chunks per iteration")
    minibatch: int = _f(64, "chunks per FPO minibatch")
    rl_lr: float = _f(1e-5, "action-head learning rate (AdamW)")
    max_grad_norm: float = _f(5.0, "gradient-norm clip")
    max_log_ratio: float = _f(5.0, "straight-through clamp of the FPO log-ratio")
    reward: str = _f("combined", "reward: traj, goal or combined (the ablation)")
    lam_traj: float = _f(1.0, "lambda_traj of the combined reward")
    lam_goal: float = _f(5.0, "lambda_goal of the combined reward (= N: the goal term, paid once, weighs as "
                          "much as the N trajectory terms)")
    unipc_steps: int = _f(10, "UniPC steps of the WAM sampler")
    shift: float = _f(3.0, "flow shift of the sampler's time grid")
    # evaluation
    eval_episodes: int = _f(50, "closed-loop evaluation episodes in UR5Sim per checkpoint")
    eval_first_seed: int = _f(EVAL_SEED, "first held-out evaluation seed")
    pictures: int = _f(2, "evaluation episodes that get imagined/world-model/simulator strips")

    def resolved(self) -> "Config":
        cfg = replace(self)
        if cfg.task not in ur5.TASKS:
            raise ValueError(f"task must be one of {ur5.TASKS}, got {cfg.task!r}")
        if not cfg.views or any(c not in ur5.CAMERAS for c in cfg.views):
            raise ValueError(f"cameras must be names from {ur5.CAMERAS}, got {cfg.cameras!r}")
        if cfg.reward not in ("traj", "goal", "combined"):
            raise ValueError(f"reward must be traj, goal or combined, got {cfg.reward!r}")
        cfg.demos = cfg.demos or PAPER_DEMOS[cfg.task]
        if cfg.demos < 5 or cfg.play_episodes < 5:
            raise ValueError("demos and play_episodes must be >= 5 (the 4:1 split must leave validation episodes)")
        cfg.out = cfg.out or os.path.join("runs", cfg.task)
        return cfg

    @property
    def lambdas(self):
        return {"traj": (self.lam_traj, 0.0), "goal": (0.0, self.lam_goal), "combined": (self.lam_traj, self.lam_goal)}[
            self.reward]

    @property
    def views(self) -> tuple:
        return tuple(c.strip() for c in self.cameras.split(",") if c.strip())

    def wam_config(self) -> WAMConfig:
        return WAMConfig(image_size=self.image_size, latent_size=self.latent_size, width=self.wam_width,
                         depth=self.wam_depth, head_width=self.head_width, head_depth=self.head_depth,
                         cameras=self.views)

    def wm_config(self) -> WMConfig:
        return WMConfig(image_size=self.latent_size, width=self.wm_width, depth=self.wm_depth, cameras=self.views)


# The smoke run: a handful of laptop demonstrations and models that train in seconds.
TINY = dict(demos=10, play_episodes=20, wam_width=64, wam_depth=2, head_width=64, head_depth=1, sft_steps=500,
            sft_batch=16, sft_lr=1e-3, val_every=100, wm_width=64, wm_depth=2, wm_steps=500, wm_batch=16, wm_lr=1e-3,
            iterations=3, groups=2, group_size=4, chunks=3, epochs=1, minibatch=8, eval_episodes=10, pictures=1,
            snapshot_every=0, classifier_steps=200)


class Log:
    """Progress on stdout and one JSON object per line in ``metrics.jsonl``."""

    def __init__(self, out: str):
        os.makedirs(out, exist_ok=True)
        self.path = os.path.join(out, "metrics.jsonl")

    def __call__(self, stage: str, **row):
        with open(self.path, "a") as f:
            f.write(json.dumps({"stage": stage, **row}) + "\n")


def _eta(start: float, done: int, total: int) -> str:
    el = time.time() - start
    return f"{el:6.1f}s elapsed, ETA {el / max(done, 1) * (total - done):6.1f}s"


# ------------------------------------------------------------------------------------ data


def _perturbed_expert(env: ur5.UR5Sim, rng: np.random.Generator, scale: float):
    """The expert's chunk plus a smooth random joint offset and sometimes a flipped gripper: the
    non-expert actions a world model must see to judge a policy's actions."""

    def policy(obs):
        chunk = env.expert_chunk()
        offset = rng.normal(0, scale, 6) * np.linspace(0.3, 1.0, len(chunk))[:, None]
        chunk[:, :6] += offset
        if rng.random() < 0.1:
            chunk[:, 6] = 1.0 - chunk[:, 6]
        return chunk

    return policy


def _random_walk(rng: np.random.Generator, scale: float):
    """Smooth random joint motion from wherever the arm is, random gripper."""

    def policy(obs):
        steps = np.cumsum(rng.normal(0, scale, (ur5.CHUNK, 6)), 0)
        return np.column_stack([obs.joints + steps, np.full(ur5.CHUNK, float(rng.random() < 0.3))])

    return policy


def collect(task: str, count: int, first_seed: int, kind: str, image_size: int, cameras=("front", "wrist"),
            log=print) -> list:
    """``count`` episodes from seeds first_seed.. with the expert ("expert") or play policies ("play")."""
    env = ur5.UR5Sim(task, image_size=image_size, cameras=cameras)
    rng = np.random.default_rng(first_seed)
    episodes, start = [], time.time()
    for i in range(count):
        if kind == "expert":
            policy = ur5.expert_policy(env)
        elif i % 4 == 3:
            policy = _random_walk(rng, 0.05)
        else:
            policy = _perturbed_expert(env, rng, scale=rng.choice([0.05, 0.15, 0.3]))
        episodes.append(ur5.record_episode(env, policy, seed=first_seed + i, stop_on_success=kind == "expert"))
        if (i + 1) % max(1, count // 5) == 0 or i + 1 == count:
            log(f"  {kind} episodes {i + 1}/{count}  {_eta(start, i + 1, count)}")
    return episodes


def _resize_u8(images: np.ndarray, size: int) -> torch.Tensor:
    """uint8 ``[T, V, H, W, 3]`` to uint8 video frames ``[T, V, 3, size, size]``."""
    x = torch.as_tensor(images).permute(0, 1, 4, 2, 3).float()
    if x.shape[-1] != size:
        x = F.interpolate(x.flatten(0, 1), size=(size, size), mode="bilinear", antialias=True,
                          align_corners=False).unflatten(0, x.shape[:2])
    return x.round().clamp(0, 255).to(torch.uint8)


def pose_stream(ep: dict, control_hz: float, pose_hz: float) -> np.ndarray:
    """The commanded tool0 pose + gripper of an episode at pose_hz, from t = 0: ``[1 + T * r, 7]``
    (T_a applied to the whole episode, so training sees exactly what the rollout feeds)."""
    start = np.append(ep["tcp"][0], ep["gripper"][0])
    stream = rollout.T_a(torch.as_tensor(ep["actions"][None]), torch.as_tensor(start[None]), control_hz, pose_hz)
    return np.concatenate([start[None], stream[0].double().numpy()])


class Chunks:
    """Every (episode, t) training example of a set of episodes, frames stored once at ``size``."""

    def __init__(self, episodes: list, size: int, chunk: int = ur5.CHUNK, control_hz: float = 10.0,
                 pose_hz: float = 20.0):
        self.chunk, self.rate = chunk, int(pose_hz / control_hz)
        self.frames = torch.cat([_resize_u8(ep["images"], size) for ep in episodes])
        self.actions = torch.as_tensor(np.concatenate([ep["actions"] for ep in episodes]), dtype=torch.float32)
        self.poses = torch.as_tensor(np.concatenate([pose_stream(ep, control_hz, pose_hz) for ep in episodes]),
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

    def wm_batch(self, idx, cfg: WMConfig) -> dict:
        """History + current frame, pose history and future poses, and the next T_w frames."""
        r = self.rate
        frames = self._rows(idx, range(-cfg.history_frames, 1), 0, lambda T: T, "f0")
        target = self._rows(idx, range(1, cfg.frames + 1), 0, lambda T: T, "f0")
        t_p = self.index["t"][idx] * r
        ph = torch.as_tensor(self.index["p0"][idx][:, None] + np.clip(t_p[:, None] + np.arange(1 - cfg.history_poses, 1), 0, None))
        pf = torch.as_tensor(self.index["p0"][idx][:, None] + np.minimum(
            t_p[:, None] + np.arange(1, cfg.future_poses + 1), (self.index["T"][idx] * r)[:, None]))
        return {"images": self.frames[frames].float(), "poses_history": self.poses[ph], "poses_future": self.poses[pf],
                "target": self.frames[target].float()}


def split(episodes: list):
    """The paper's 4:1 train/test split, by episode (every fifth episode is held out)."""
    return [e for i, e in enumerate(episodes) if i % 5 != 4], [e for i, e in enumerate(episodes) if i % 5 == 4]


# ------------------------------------------------------------------------------------ supervised training


def fit(name: str, model, train_loss, val_loss, n_train: int, val_idx: list, steps: int, batch: int, lr: float,
        val_every: int, ckpt: str, seed: int, log: Log, extra: dict | None = None, snapshot_every: int = 0) -> float:
    """AdamW with warm-up and cosine decay on ``train_loss(indices, generator)``; every
    ``val_every`` steps the mean ``val_loss`` over the fixed ``val_idx`` batches (fixed noise too)
    decides the checkpoint: the lowest validation loss is kept (the paper's selection). The best
    so far lives in ``ckpt + ".partial"`` and becomes ``ckpt`` when training ends, so ``ckpt``
    exists only for a finished stage (what ``--resume`` relies on). Every ``snapshot_every`` steps
    the current weights are also kept as ``<ckpt stem>_step<k>.pt``."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / steps)))
    best, start = math.inf, time.time()
    for step in range(1, steps + 1):
        model.train()
        loss = train_loss(torch.randint(n_train, (batch,), generator=g).numpy(), g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if snapshot_every and step % snapshot_every == 0:
            model.save(f"{os.path.splitext(ckpt)[0]}_step{step}.pt", step=step, **(extra or {}))
        if step % val_every == 0 or step == steps:
            model.eval()
            with torch.no_grad():
                val = float(np.mean([val_loss(v, torch.Generator().manual_seed(1000 + i)).item()
                                     for i, v in enumerate(val_idx)]))
            if val < best:
                best = val
                model.save(f"{ckpt}.partial", step=step, val_loss=val, **(extra or {}))
            print(f"[{name}] step {step:5d}/{steps}  loss {loss.item():.4f}  val {val:.4f}  best {best:.4f}  "
                  f"{_eta(start, step, steps)}", flush=True)
            log(name, step=step, loss=loss.item(), val_loss=val, best_val_loss=best, elapsed_s=time.time() - start)
    os.replace(f"{ckpt}.partial", ckpt)
    return best


def _val_idx(n: int, batch: int, count: int = 8) -> list:
    rng = np.random.default_rng(0)
    return [rng.integers(0, n, batch) for _ in range(count)]


def train_wam(cfg: Config, train_eps, val_eps, log: Log, video: bool = True) -> WorldActionModel:
    """SFT: joint flow matching of video and actions on the training demonstrations (``sft.pt``);
    ``video=False`` trains the same model without its video stream, the pi0-style action-only
    baseline of the experiments (``action_only.pt``)."""
    torch.manual_seed(cfg.seed)
    model = WorldActionModel(replace(cfg.wam_config(), **({} if video else {"future_frames": 0})))
    model.set_action_stats(np.concatenate([e["actions"] for e in train_eps]))
    tr, va = Chunks(train_eps, cfg.latent_size), Chunks(val_eps, cfg.latent_size)
    name = "sft" if video else "action_only"
    times, path = model.video_times(), os.path.join(cfg.out, f"{name}.pt")
    fit(name, model, lambda idx, g: model.sft_loss(tr.wam_batch(idx, times), generator=g),
        lambda idx, g: model.sft_loss(va.wam_batch(idx, times), generator=g), len(tr), _val_idx(len(va), cfg.sft_batch),
        cfg.sft_steps, cfg.sft_batch, cfg.sft_lr, cfg.val_every, path, cfg.seed, log, {"task": cfg.task},
        cfg.snapshot_every if video else 0)
    return WorldActionModel.load(path)


def train_world_model(cfg: Config, train_eps, val_eps, log: Log) -> ActionConditionedWorldModel:
    """The world model on demonstrations and play data; frozen from here on."""
    torch.manual_seed(cfg.seed + 1)
    model = ActionConditionedWorldModel(cfg.wm_config())
    tr, va = Chunks(train_eps, cfg.latent_size), Chunks(val_eps, cfg.latent_size)
    model.set_pose_stats(tr.poses)
    path, wcfg = os.path.join(cfg.out, "world_model.pt"), model.config
    fit("world_model", model, lambda idx, g: model.loss(tr.wm_batch(idx, wcfg)),
        lambda idx, g: model.loss(va.wm_batch(idx, wcfg)), len(tr), _val_idx(len(va), cfg.wm_batch),
        cfg.wm_steps, cfg.wm_batch, cfg.wm_lr, cfg.val_every, path, cfg.seed, log, {"task": cfg.task})
    return ActionConditionedWorldModel.load(path).freeze()


def psnr_table(model: ActionConditionedWorldModel, episodes: list, size: int, batch: int = 64,
               changed: float = 8.0) -> dict:
    """PSNR of the world model's predicted frames on held-out clips, against copying the last frame:
    over all pixels, and over the pixels the clip changes (any channel by more than ``changed``
    levels from the last observed frame), where the static background cannot hide the difference."""
    data = Chunks(episodes, size)
    se = dict(model=0.0, copy=0.0, model_changed=0.0, copy_changed=0.0)
    n = n_changed = 0
    with torch.no_grad():
        for s in range(0, len(data), batch):
            b = data.wm_batch(np.arange(s, min(s + batch, len(data))), model.config)
            pred, copy = model.predict(b["images"], b["poses_history"], b["poses_future"]), b["images"][:, -1:]
            moving = ((b["target"] - copy).abs() > changed).any(-3, keepdim=True).expand_as(b["target"])
            for name, guess in (("model", pred), ("copy", copy)):
                err = (guess - b["target"]).pow(2)
                se[name] += err.sum().item()
                se[f"{name}_changed"] += err[moving].sum().item()
            n += b["target"].numel()
            n_changed += int(moving.sum())

    def to_psnr(e, count):
        return None if count == 0 else math.inf if e == 0 else 10 * math.log10(255.0**2 * count / e)

    return {"psnr_model": to_psnr(se["model"], n), "psnr_copy_last": to_psnr(se["copy"], n),
            "psnr_model_changed": to_psnr(se["model_changed"], n_changed),
            "psnr_copy_last_changed": to_psnr(se["copy_changed"], n_changed),
            "changed_fraction": n_changed / n, "clips": len(data)}


def _db(psnr: float | None) -> str:
    return "-" if psnr is None else f"{psnr:.2f}"  # None: no pixel changed


# ------------------------------------------------------------------------------------ the success classifier


class SuccessClassifier(torch.nn.Module):
    """The frozen, instruction-conditioned success classifier of the experiments (Q1, Q3, Q4): a
    small CNN on one multi-view frame ``[B, V, 3, S, S]`` on [0, 255] plus a bag of the
    instruction's words, giving the logit of ``success()``. Trained on simulator frames with the
    simulator's labels; it scores imagined and predicted frames alike."""

    def __init__(self, size: int = 32, views: int = 2, width: int = 32):
        super().__init__()
        self.vocab, self.size = VOCAB, size
        c = lambda i, o: torch.nn.Sequential(torch.nn.Conv2d(i, o, 3, 2, 1), torch.nn.GELU())  # noqa: E731
        self.conv = torch.nn.Sequential(c(3 * views, width), c(width, 2 * width), c(2 * width, 2 * width))
        self.words = torch.nn.EmbeddingBag(len(VOCAB), 2 * width, mode="mean", padding_idx=0)
        self.head = torch.nn.Sequential(torch.nn.Linear(4 * width, 64), torch.nn.GELU(), torch.nn.Linear(64, 1))

    def forward(self, frames: torch.Tensor, instructions: list) -> torch.Tensor:
        x = to_latent_frames(frames, self.size).flatten(1, 2)
        h = self.conv(x).mean((-2, -1))
        return self.head(torch.cat([h, self.words(tokenize(instructions, self.vocab))], -1))[:, 0]

    @torch.no_grad()
    def prob(self, frames, instructions) -> torch.Tensor:
        return torch.sigmoid(self(torch.as_tensor(frames).float(), instructions))


def _labelled_frames(episodes: list, size: int):
    frames = torch.cat([_resize_u8(ep["images"], size) for ep in episodes])
    labels = torch.as_tensor(np.concatenate([ep["successes"] for ep in episodes]), dtype=torch.float32)
    texts = [str(ep["instruction"]) for ep in episodes for _ in range(len(ep["images"]))]
    return frames, labels, texts


def train_classifier(train_eps: list, val_eps: list, size: int, steps: int, seed: int, log: Log, path: str):
    """Balanced minibatches of labelled simulator frames, blurred and noised at random so that the
    blurry predictions of the models are not out of distribution; returns (model, held-out accuracy)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    frames, labels, texts = _labelled_frames(train_eps, size)
    model = SuccessClassifier(size, views=frames.shape[1])
    pos, neg = torch.nonzero(labels > 0.5)[:, 0], torch.nonzero(labels < 0.5)[:, 0]
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError("the classifier needs both successful and failed frames in its training episodes")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    start = time.time()
    for step in range(1, steps + 1):
        idx = torch.cat([pos[torch.randint(len(pos), (32,), generator=g)], neg[torch.randint(len(neg), (32,), generator=g)]])
        x = frames[idx].float()
        blur = torch.rand(len(x), generator=g) < 0.5
        soft = F.interpolate(F.interpolate(x.flatten(1, 2), scale_factor=0.5, mode="area"), size=x.shape[-2:],
                             mode="bilinear").unflatten(1, x.shape[1:3])
        x = torch.where(blur[:, None, None, None, None], soft, x)
        x = (x + torch.randn(x.shape, generator=g) * 255 * 0.1 * torch.rand(len(x), 1, 1, 1, 1, generator=g)).clamp(0, 255)
        loss = F.binary_cross_entropy_with_logits(model(x, [texts[i] for i in idx]), labels[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % max(1, steps // 4) == 0 or step == steps:
            print(f"[classifier] step {step:5d}/{steps}  loss {loss.item():.4f}  {_eta(start, step, steps)}", flush=True)
    model.eval()
    vf, vl, vt = _labelled_frames(val_eps, size)
    with torch.no_grad():
        pred = torch.cat([model.prob(vf[s:s + 256], vt[s:s + 256]) for s in range(0, len(vf), 256)]) > 0.5
    acc = {"accuracy": (pred == (vl > 0.5)).float().mean().item(),
           "accuracy_success": (pred[vl > 0.5]).float().mean().item() if (vl > 0.5).any() else None,
           "accuracy_failure": (~pred[vl < 0.5]).float().mean().item(), "frames": len(vl)}
    log("classifier", **acc)
    torch.save({"size": size, "views": frames.shape[1], "state_dict": model.state_dict(), **acc}, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)
    return model, acc


def load_classifier(path: str) -> SuccessClassifier:
    ckpt = torch.load(path, weights_only=True)
    model = SuccessClassifier(ckpt["size"], ckpt["views"])
    model.load_state_dict(ckpt["state_dict"])
    return model.eval().requires_grad_(False)


# ------------------------------------------------------------------------------------ evaluation in UR5Sim


def wilson(k: int, n: int, z: float = 1.96):
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def _strip(rows: list, labels: list, scale: int = 2):
    """One PNG-ready image: each row a list of frames uint8 [V, H, W, 3] (views side by side)."""
    from PIL import Image, ImageDraw

    cells = [[np.concatenate(list(f), 1) for f in row] for row in rows]
    h = max(c.shape[0] for r in cells for c in r)
    cells = [[np.asarray(Image.fromarray(c).resize((c.shape[1] * h // c.shape[0], h))) for c in r] for r in cells]
    pad = lambda c: np.pad(c, ((2, 2), (2, 2), (0, 0)), constant_values=255)  # noqa: E731
    grid = np.concatenate([np.concatenate([pad(c) for c in r], 1) for r in cells], 0)
    img = Image.fromarray(grid).resize((grid.shape[1] * scale, grid.shape[0] * scale), Image.NEAREST)
    canvas = Image.new("RGB", (img.width + 110, img.height), "white")
    canvas.paste(img, (110, 0))
    draw = ImageDraw.Draw(canvas)
    for i, label in enumerate(labels):
        draw.text((4, (i + 0.45) * img.height / len(labels)), label, fill="black")
    return canvas


def _video_to_frames(video: torch.Tensor) -> np.ndarray:
    """Float video [T, V, 3, H, W] to uint8 frames [T, V, H, W, 3]."""
    return video.round().clamp(0, 255).to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()


@torch.no_grad()
def evaluate(wam: WorldActionModel, task: str, episodes: int, first_seed: int, *, seed: int = 0,
             unipc_steps: int = 10, shift: float = 3.0, world_model=None, picture_dir: str | None = None,
             pictures: int = 0, tag: str = "eval", pool: int = 16) -> dict:
    """Closed-loop success of a WAM in UR5Sim on seeds first_seed .. first_seed + episodes - 1.

    Each chunk is sampled for all running episodes at once and executed row by row; an episode
    ends at the first control step where ``success()`` holds, or at the task's time limit. Time is
    simulated seconds (control steps / control_hz). The first ``pictures`` episodes get, per chunk,
    a strip with the imagined video V^C, the world model's consequence V^W of the same actions from
    the same real observation, and what the simulator did, at the WAM's frame times."""
    wam.eval()
    g = torch.Generator().manual_seed(seed)
    envs = [ur5.UR5Sim(task, image_size=wam.config.image_size, cameras=wam.config.cameras)
            for _ in range(min(pool, episodes))]
    times = wam.video_times()
    results = []
    for w0 in range(0, episodes, len(envs)):
        seeds = list(range(first_seed + w0, first_seed + min(w0 + len(envs), episodes)))
        run = list(range(len(seeds)))
        obs = [envs[i].reset(s) for i, s in enumerate(seeds)]
        steps, done = [0] * len(seeds), [False] * len(seeds)
        hist = {}  # the world-model histories of the pictured episodes
        for k in range(envs[0].max_chunks):
            run = [i for i in run if not done[i]]
            if not run:
                break
            _, video_c, actions = wam.sample(np.stack([obs[i].images for i in run]),
                                             [envs[i].instruction for i in run], generator=g,
                                             num_steps=unipc_steps, shift=shift)
            for j, i in enumerate(run):
                env, start_obs, frames = envs[i], obs[i], []
                for row in actions[j].double().numpy():
                    obs[i] = env.step(row[None])
                    steps[i] += 1
                    frames.append(obs[i].images)
                    if env.success():
                        done[i] = True
                        break
                ep = w0 + i
                if world_model is not None and picture_dir and ep < pictures:
                    if k == 0:
                        hist[ep] = rollout.WorldModelHistory(world_model, start_obs.images[None], np.append(
                            start_obs.tcp, start_obs.gripper)[None], env.control_hz)
                    _picture(hist[ep], start_obs, frames, actions[j], video_c[j], times, env.control_hz,
                             os.path.join(picture_dir, f"{tag}_ep{ep}_chunk{k}.png"))
        results += [(done[i], steps[i], steps[i] / envs[i].control_hz, seeds[i]) for i in range(len(seeds))]
    ok = [r for r in results if r[0]]
    s = len(ok)
    out = {"success_rate": s / episodes, "successes": s, "episodes": episodes, "ci95": wilson(s, episodes),
           "first_seed": first_seed, "successful_seeds": [r[3] for r in ok]}
    for name, col in (("time_s", 2), ("control_steps", 1)):
        vals = [r[col] for r in ok]
        out[f"mean_{name}"] = float(np.mean(vals)) if vals else None
        out[f"median_{name}"] = float(np.median(vals)) if vals else None
    return out


def _picture(history, start_obs, frames, actions, video_c, times, control_hz, path):
    """Save the gap strip of one executed chunk (see ``evaluate``), then advance the episode's
    world-model history with what the simulator's cameras saw."""
    video_w, future = history.predict(actions[None])
    w_idx = [round(t / control_hz * history.world_model.config.frame_hz) - 1 for t in times]
    sim = [frames[min(t, len(frames)) - 1] for t in times]
    _strip([list(_video_to_frames(video_c[1:])), list(_video_to_frames(video_w[0, w_idx])), sim],
           ["imagined V^C", "world model V^W", "simulator"]).save(path)
    history.advance(rollout.as_video(np.stack(frames)).transpose(0, 1), future)


# ------------------------------------------------------------------------------------ RL (Alg. 1)


@torch.no_grad()
def trunk_cache(wam: WorldActionModel, z, tau, eps, cond: Condition, batch: int = 256):
    """The frozen trunk's output at every probe (z^(q), tau_q, c): rows chunk-major, like
    ``fpo.action_cfm_loss`` asks for. Computed once per iteration, reused by every epoch."""
    Q, v_fut, feats = tau.shape[1], [], []
    for s in range(0, len(z), batch):
        rows = slice(s, s + batch)
        z_q = fpo.renoise(z[rows], tau[rows], eps[rows], wam.mask)
        v, h = wam.trunk(z_q.flatten(0, 1), tau[rows].reshape(-1), cond[rows].repeat(Q))
        v_fut.append(v)
        feats.append(h)
    return torch.cat(v_fut), torch.cat(feats)


def fpo_update(wam: WorldActionModel, roll: rollout.Rollout, adv: torch.Tensor, opt, *, epochs: int,
               minibatch: int, clip_eps: float, max_grad_norm: float, max_log_ratio: float, generator,
               reuse_trunk: bool = True) -> dict:
    """Alg. 1 lines 12-18: E epochs of minibatch updates of theta_a with `eq:clipped_fpo`, the
    ratio `eq:action_fpo_ratio` from the stored probes, L_old fixed from before the update."""
    z = roll.z.reshape(-1, wam.dim)
    tau, eps, Q = roll.probe_tau, roll.probe_eps, roll.probe_tau.shape[1]
    cache = trunk_cache(wam, z, tau, eps, roll.cond) if reuse_trunk else None

    def loss(rows):
        cond = roll.cond[rows].repeat(Q)
        flat = (rows[:, None] * Q + torch.arange(Q)).reshape(-1)
        trunk_out = None if cache is None else (cache[0][flat], cache[1][flat])
        return fpo.action_cfm_loss(lambda zq, t: wam.velocity(zq, t, cond, trunk_out=trunk_out),
                                   z[rows], tau[rows], eps[rows], wam.mask, wam.action_mask)

    order = torch.arange(len(z))
    with torch.no_grad():
        loss_old = torch.cat([loss(rows) for rows in order.split(minibatch)])
    diags, params = [], wam.action_parameters()
    for _ in range(epochs):
        for rows in torch.randperm(len(z), generator=generator).split(minibatch):
            rho = fpo.fpo_ratio(loss_old[rows], loss(rows), max_log_ratio)
            J = fpo.clipped_objective(rho, adv[rows], clip_eps)
            opt.zero_grad(set_to_none=True)
            (-J).backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            opt.step()
            diags.append({**fpo.fpo_diagnostics(rho.detach(), adv[rows], clip_eps), "objective": J.item(),
                          "grad_norm": grad_norm.item()})
    out = {k: float(np.mean([d[k] for d in diags])) for k in diags[0]}
    out.update(ratio_min=min(d["ratio_min"] for d in diags), ratio_max=max(d["ratio_max"] for d in diags),
               loss_old=loss_old.mean().item())
    return out


def rl_iteration(cfg: Config, wam, world_model, resets: list, opt, it: int, reuse_trunk: bool = True,
                 classifier: SuccessClassifier | None = None):
    """One pass of Alg. 1; everything random is seeded by (seed, iteration), so a resumed run
    repeats the uninterrupted one. With a ``classifier``, also the model-space success: the share
    of rollouts whose predicted final frame it calls successful. Returns (metrics, rollout)."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + it)
    rng = np.random.default_rng([cfg.seed, it])
    chosen = [resets[i] for i in rng.choice(len(resets), cfg.groups, replace=len(resets) < cfg.groups)]
    lam_traj, lam_goal = cfg.lambdas
    t0 = time.time()
    roll = rollout.cross_model_rollout(wam, world_model, chosen, cfg.group_size, cfg.chunks, generator=g,
                                       num_steps=cfg.unipc_steps, shift=cfg.shift, num_probes=cfg.probes,
                                       lam_traj=lam_traj, lam_goal=lam_goal)
    t1 = time.time()
    adv = reward.group_advantages(reward.suffix_returns(roll.rewards, cfg.gamma))
    stats = fpo_update(wam, roll, adv.reshape(-1), opt, epochs=cfg.epochs, minibatch=cfg.minibatch,
                       clip_eps=cfg.clip_eps, max_grad_norm=cfg.max_grad_norm, max_log_ratio=cfg.max_log_ratio,
                       generator=g, reuse_trunk=reuse_trunk)
    t2 = time.time()
    extra = {} if classifier is None else {"model_success": model_success(classifier, roll, chosen).mean().item()}
    return {"iteration": it + 1, "r_traj": roll.r_traj.mean().item(), "r_goal": roll.r_goal.mean().item(),
            "reward": roll.rewards.mean().item(), "adv_mean": adv.mean().item(), "adv_std": adv.std().item(),
            "adv_abs_max": adv.abs().max().item(), **stats, **extra, "rollout_s": t1 - t0, "update_s": t2 - t1}, roll


def model_success(classifier: SuccessClassifier, roll: rollout.Rollout, resets: list) -> torch.Tensor:
    """The classifier's success probability ``[B, G]`` for the final predicted frame of each rollout."""
    B, G = roll.r_goal.shape
    final = roll.video_w[:, :, -1, -1].flatten(0, 1).float()
    return classifier.prob(final, [r.instruction for r in resets for _ in range(G)]).reshape(B, G)


def rl_stage(cfg: Config, wam: WorldActionModel, world_model, resets: list, log: Log, resume: bool,
             classifier: SuccessClassifier | None = None):
    """Alg. 1 for ``cfg.iterations`` iterations; an atomic checkpoint after each, ``resume``
    continues from it."""
    wam.freeze_video()
    opt = torch.optim.AdamW(wam.action_parameters(), lr=cfg.rl_lr, weight_decay=0.0)
    path, first = os.path.join(cfg.out, "rl.pt"), 0
    if resume and os.path.exists(path):
        ckpt = torch.load(path, weights_only=True)
        wam.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        first = int(ckpt["iteration"])
        print(f"[rl] resuming after iteration {first}", flush=True)
    start = time.time()
    for it in range(first, cfg.iterations):
        row, _ = rl_iteration(cfg, wam, world_model, resets, opt, it, classifier=classifier)
        log("rl", **row)
        print(f"[rl] iter {it + 1:3d}/{cfg.iterations}  reward {row['reward']:9.1f} (traj {row['r_traj']:8.1f}, goal "
              f"{row['r_goal']:8.1f})  ratio [{row['ratio_min']:.3f}, {row['ratio_max']:.3f}]  clip "
              f"{row['clip_frac']:.3f}  kl {row['approx_kl']:.2e}  rollout {row['rollout_s']:.1f}s update "
              f"{row['update_s']:.1f}s" + (f"  model success {row['model_success']:.2f}" if classifier else "")
              + f"  {_eta(start, it + 1 - first, cfg.iterations - first)}", flush=True)
        wam.save(path, optimizer=opt.state_dict(), iteration=it + 1, task=cfg.task)
    return wam


def sim_outcomes(task: str, resets: list, actions: torch.Tensor, image_size: int = 64) -> np.ndarray:
    """Ground truth the paper could not measure: execute each rollout's action chunks
    ``[B, G, N, H_a, 7]`` open loop in UR5Sim from its reset's seed; success ``[B, G]`` if
    ``success()`` holds at any control step."""
    env = ur5.UR5Sim(task, image_size=image_size, cameras=("front",))
    B, G = actions.shape[:2]
    out = np.zeros((B, G), bool)
    for b in range(B):
        for i in range(G):
            env.reset(resets[b].seed)
            for row in actions[b, i].reshape(-1, 7).double().numpy():
                env.step(row[None])
                if env.success():
                    out[b, i] = True
                    break
    return out


def auroc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (ties count one half); NaN
    when one class is absent."""
    s, y = np.asarray(scores, float).ravel(), np.asarray(labels, bool).ravel()
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    return float(greater / (len(pos) * len(neg)))


def resets_from(episodes: list) -> list:
    """D_reset: the initial observation of each demonstration, its instruction, and its final
    frame as the goal image I_g* (a predefined visual goal for that reset)."""
    return [rollout.Reset(ep["images"][0], str(ep["instruction"]), ep["images"][-1],
                          np.append(ep["tcp"][0], ep["gripper"][0]), ep.get("seed")) for ep in episodes]


# ------------------------------------------------------------------------------------ the pipeline


def _episodes(path: str, resume: bool, make):
    if resume and os.path.exists(path):
        return ur5.load_episodes(path)
    eps = make()
    ur5.save_episodes(path, eps)
    return eps


def run(cfg: Config, resume: bool = False) -> dict:
    """Demonstrations, play data, SFT, world model, RL, and the SFT-vs-RL evaluation."""
    cfg = cfg.resolved()
    os.makedirs(cfg.out, exist_ok=True)
    if not resume and os.path.exists(os.path.join(cfg.out, "metrics.jsonl")):
        os.remove(os.path.join(cfg.out, "metrics.jsonl"))
    log, wall, t_all = Log(cfg.out), {}, time.time()
    with open(os.path.join(cfg.out, "config.json"), "w") as f:
        json.dump(asdict(cfg), f, indent=1)

    def stage(name, fn):
        t = time.time()
        print(f"== {name}", flush=True)
        result = fn()
        wall[name] = time.time() - t
        log("wall", name=name, seconds=wall[name])
        return result

    demos = stage("demonstrations", lambda: _episodes(os.path.join(cfg.out, "demos.npz"), resume, lambda: collect(
        cfg.task, cfg.demos, DEMO_SEED, "expert", cfg.image_size, cfg.views)))
    play = stage("play data", lambda: _episodes(os.path.join(cfg.out, "play.npz"), resume, lambda: collect(
        cfg.task, cfg.play_episodes, PLAY_SEED, "play", cfg.image_size, cfg.views)))
    train_eps, test_eps = split(demos)
    play_train, play_val = split(play)
    print(f"   {len(train_eps)} train / {len(test_eps)} test demonstrations, {len(play)} play episodes "
          f"(expert success {np.mean([e['success'] for e in demos]):.2f})", flush=True)
    sft_path, wm_path = os.path.join(cfg.out, "sft.pt"), os.path.join(cfg.out, "world_model.pt")
    wam = stage("sft", lambda: WorldActionModel.load(sft_path) if resume and os.path.exists(sft_path)
                else train_wam(cfg, train_eps, test_eps, log))
    wm = stage("world model", lambda: ActionConditionedWorldModel.load(wm_path).freeze()
               if resume and os.path.exists(wm_path) else train_world_model(cfg, train_eps + play_train, play_val, log))
    psnr = psnr_table(wm, play_val, cfg.latent_size)
    log("world_model_psnr", **psnr)
    print(f"   world model PSNR on held-out play clips {psnr['psnr_model']:.2f} dB vs copy-last-frame "
          f"{psnr['psnr_copy_last']:.2f} dB; on the {psnr['changed_fraction']:.1%} of pixels that change "
          f"{_db(psnr['psnr_model_changed'])} vs {_db(psnr['psnr_copy_last_changed'])} dB", flush=True)
    clf_path = os.path.join(cfg.out, "classifier.pt")
    if resume and os.path.exists(clf_path):
        classifier = load_classifier(clf_path)
    else:
        classifier = stage("classifier", lambda: train_classifier(train_eps + play_train, test_eps + play_val,
                                                                  cfg.latent_size, cfg.classifier_steps, cfg.seed,
                                                                  log, clf_path)[0])
    rl_wam = stage("rl", lambda: rl_stage(cfg, WorldActionModel.load(sft_path), wm, resets_from(train_eps), log,
                                          resume, classifier))
    pictures = os.path.join(cfg.out, "pictures")
    os.makedirs(pictures, exist_ok=True)
    results = {}
    for name, model in (("sft", wam), ("rl", rl_wam)):
        results[name] = stage(f"eval {name}", lambda model=model, name=name: evaluate(
            model, cfg.task, cfg.eval_episodes, cfg.eval_first_seed, seed=cfg.seed, unipc_steps=cfg.unipc_steps,
            shift=cfg.shift, world_model=wm, picture_dir=pictures, pictures=cfg.pictures, tag=name))
        log("eval", checkpoint=name, **results[name])
    wall["total"] = time.time() - t_all
    summary = {"task": cfg.task, "eval": results, "world_model_psnr": psnr, "wall_s": wall}
    with open(os.path.join(cfg.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(table(results))
    print(f"wall time {wall['total']:.1f}s  ({', '.join(f'{k} {v:.1f}s' for k, v in wall.items() if k != 'total')})")
    return summary


def table(results: dict) -> str:
    """The Tables I/II row format: success (95% CI), mean/median time and control steps."""
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    lines = [f"{'policy':8s} {'success':>8s} {'95% CI':>13s} {'n':>4s} {'time mean/median (s)':>22s} "
             f"{'steps mean/median':>18s}"]
    for name, r in results.items():
        lines.append(f"{name:8s} {r['success_rate']:8.1%} {'[' + format(r['ci95'][0], '.2f') + ', ' + format(r['ci95'][1], '.2f') + ']':>13s} "
                     f"{r['successes']:4d} {fmt(r['mean_time_s'], '.1f') + ' / ' + fmt(r['median_time_s'], '.1f'):>22s} "
                     f"{fmt(r['mean_control_steps'], '.1f') + ' / ' + fmt(r['median_control_steps'], '.0f'):>18s}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ the experiments (Q1-Q4)


def held_out_resets(task: str, count: int, first_seed: int, image_size: int = 64, goals: bool = True,
                    cameras=("front", "wrist")) -> list:
    """Reset states of UR5Sim seeds first_seed.. (never used for training); with ``goals`` the goal
    image is the final frame of the expert from that state (privileged, simulator only)."""
    env = ur5.UR5Sim(task, image_size=image_size, cameras=cameras)
    out = []
    for s in range(first_seed, first_seed + count):
        if goals:
            ep = ur5.record_episode(env, ur5.expert_policy(env), seed=s)
            out += resets_from([ep])
        else:
            obs = env.reset(s)
            out.append(rollout.Reset(obs.images, env.instruction, obs.images, np.append(obs.tcp, obs.gripper), s))
    return out


@torch.no_grad()
def paired_rollout(wam, world_model, resets: list, group_size: int, num_chunks: int, *, generator=None,
                   num_steps: int = 10, shift: float = 3.0, control_hz: float = 10.0):
    """Q1's pair from each reset (the paper's Sec. "Model-Space Video-Consequence Gap"): the WAM's
    video stream recursively conditioned on its own predictions, and the world model's
    consequences of the same action chunks from the same initial observation. Returns the two
    final frames ``[M, V, 3, S, S]`` and the actions ``[M, N, H_a, 7]`` (M = B * G)."""
    G = group_size
    instructions = [r.instruction for r in resets for _ in range(G)]
    history = rollout.WorldModelHistory(world_model, np.repeat(np.stack([r.images for r in resets]), G, 0),
                                        np.repeat(np.stack([r.pose for r in resets]), G, 0), control_hz)
    obs, actions = rollout.ext_obs(history.frames), []
    for _ in range(num_chunks):
        video_c, a = wam.decode(wam.sample_latent(wam.condition(obs, instructions), generator, num_steps, shift))
        video_w, future = history.predict(a)
        history.advance(video_w, future)
        obs = rollout.ext_obs(video_c)  # the imagination fed back: this measures the WAM's own belief
        actions.append(a)
    return world_model.resize(video_c[:, -1]), video_w[:, -1], torch.stack(actions, 1)


def q1(run: str, inits: int = 20, per_init: int = 5, chunks: int = 5, seed: int = 0) -> dict:
    """Q1, Fig. fig:sft_gap: at every SFT snapshot of ``run``, the classifier's success on the
    imagined and on the world-model terminal frames of paired rollouts from held-out states, plus
    the simulator's verdict on executing the same actions."""
    cfg = Config(**json.load(open(os.path.join(run, "config.json"))))
    wm = ActionConditionedWorldModel.load(os.path.join(run, "world_model.pt")).freeze()
    clf = load_classifier(os.path.join(run, "classifier.pt"))
    snaps = sorted((int(f[len("sft_step"):-3]), f) for f in os.listdir(run) if f.startswith("sft_step") and f.endswith(".pt"))
    if not snaps:
        raise ValueError(f"{run} holds no SFT snapshots sft_step<k>.pt (train with --snapshot-every > 0)")
    resets = held_out_resets(cfg.task, inits, cfg.eval_first_seed + 500_000, cfg.image_size, goals=False,
                             cameras=cfg.views)
    rows = []
    for step, name in snaps:
        wam = WorldActionModel.load(os.path.join(run, name)).eval()
        img, con, acts = paired_rollout(wam, wm, resets, per_init, chunks, generator=torch.Generator().manual_seed(seed),
                                        num_steps=cfg.unipc_steps, shift=cfg.shift)
        texts = [r.instruction for r in resets for _ in range(per_init)]
        truth = sim_outcomes(cfg.task, resets, acts.reshape(inits, per_init, *acts.shape[1:]), cfg.image_size)
        rows.append({"step": step, "imagined": (clf.prob(img, texts) > 0.5).float().mean().item(),
                     "consequence": (clf.prob(con, texts) > 0.5).float().mean().item(),
                     "simulator": float(truth.mean()), "rollouts": inits * per_init})
        print(f"[q1] step {step:5d}: imagined {rows[-1]['imagined']:.2f}  world model {rows[-1]['consequence']:.2f}  "
              f"simulator {rows[-1]['simulator']:.2f}", flush=True)
    steps = [r["step"] for r in rows]
    save_row([figure({k: (steps, [r[k] for r in rows]) for k in ("imagined", "consequence", "simulator")},
                     f"Q1 {cfg.task}: success during SFT ({inits} x {per_init} paired rollouts)", "SFT step",
                     "success")], os.path.join(run, "q1.png"))
    _write(os.path.join(run, "q1.json"), {"rows": rows, "classifier": _classifier_stats(run)})
    return {"rows": rows}


def _classifier_stats(run: str) -> dict:
    ckpt = torch.load(os.path.join(run, "classifier.pt"), weights_only=True)
    return {k: ckpt[k] for k in ("accuracy", "accuracy_success", "accuracy_failure", "frames")}


def _write(path: str, obj) -> None:
    with open(f"{path}.tmp", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(f"{path}.tmp", path)


def q2(cfg: Config, seeds: list, out: str) -> dict:
    """Q2, Tables I and II: SFT and RL success on held-out states for several training seeds (the
    demonstrations, play data, world model and classifier of the first seed are shared, as a
    pretrained world model is), and the action-only flow policy trained on the same demonstrations."""
    results, shared = {}, ("demos.npz", "play.npz", "world_model.pt", "classifier.pt")
    for n, s in enumerate(seeds):
        run_dir = os.path.join(out, f"seed{s}")
        os.makedirs(run_dir, exist_ok=True)
        for name in shared if n else ():
            src, dst = os.path.join(out, f"seed{seeds[0]}", name), os.path.join(run_dir, name)
            if not os.path.exists(dst):
                os.link(src, dst)
        results[s] = run(replace(cfg, seed=s, out=run_dir), resume=True)["eval"]
    base_dir = os.path.join(out, f"seed{seeds[0]}")
    base_path = os.path.join(base_dir, "action_only.pt")
    if not os.path.exists(base_path):
        demos = ur5.load_episodes(os.path.join(base_dir, "demos.npz"))
        train_wam(replace(cfg, out=base_dir, seed=seeds[0]), *split(demos), Log(base_dir), video=False)
    baseline = evaluate(WorldActionModel.load(base_path), cfg.task, cfg.eval_episodes, cfg.eval_first_seed,
                        seed=seeds[0], unipc_steps=cfg.unipc_steps, shift=cfg.shift)
    pooled = {}
    for name in ("sft", "rl"):
        k, n = sum(results[s][name]["successes"] for s in seeds), sum(results[s][name]["episodes"] for s in seeds)
        pooled[name] = {"success_rate": k / n, "successes": k, "episodes": n, "ci95": wilson(k, n),
                        "seed_mean": float(np.mean([results[s][name]["success_rate"] for s in seeds])),
                        "seed_std": float(np.std([results[s][name]["success_rate"] for s in seeds]))}
    summary = {"task": cfg.task, "seeds": seeds, "per_seed": results, "pooled": pooled, "action_only": baseline}
    _write(os.path.join(out, "q2.json"), summary)
    print(table({**{f"{n} s{s}": results[s][n] for s in seeds for n in ("sft", "rl")}, "act-only": baseline}))
    return summary


def q3(run: str, rewards=("traj", "goal")) -> dict:
    """Q3, Fig. fig:reward_ablation: RL from the same SFT model, world model, sampler, FPO and
    budget as ``run`` (whose own RL used ``run``'s reward), varying only the reward composition."""
    cfg = Config(**json.load(open(os.path.join(run, "config.json"))))
    wm = ActionConditionedWorldModel.load(os.path.join(run, "world_model.pt")).freeze()
    clf = load_classifier(os.path.join(run, "classifier.pt"))
    train_eps = split(ur5.load_episodes(os.path.join(run, "demos.npz")))[0]
    curves = {cfg.reward: _rl_rows(run)}
    finals = {cfg.reward: json.load(open(os.path.join(run, "summary.json")))["eval"]["rl"]}
    for r in rewards:
        sub = replace(cfg, reward=r, out=os.path.join(run, f"q3_{r}"))
        os.makedirs(sub.out, exist_ok=True)
        wam = rl_stage(sub, WorldActionModel.load(os.path.join(run, "sft.pt")), wm, resets_from(train_eps),
                       Log(sub.out), resume=True, classifier=clf)
        curves[r] = _rl_rows(sub.out)
        finals[r] = evaluate(wam, cfg.task, cfg.eval_episodes, cfg.eval_first_seed, seed=cfg.seed,
                             unipc_steps=cfg.unipc_steps, shift=cfg.shift)
    panels = [figure({k: ([row["iteration"] for row in rows], [row[key] for row in rows]) for k, rows in curves.items()},
                     title, "FPO iteration", key) for key, title in (("r_traj", "trajectory reward"), ("r_goal", "goal reward"),
                                                                    ("reward", "combined reward"),
                                                                    ("model_success", "model-space success"))]
    save_row(panels, os.path.join(run, "q3.png"))
    out = {"curves": curves, "sim_success": finals}
    _write(os.path.join(run, "q3.json"), out)
    print(table(finals))
    return out


def _rl_rows(run_dir: str) -> list:
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    last = {r["iteration"]: r for r in rows if r["stage"] == "rl"}  # a resumed run may repeat an iteration
    return [last[k] for k in sorted(last)]


def q4(run: str, groups: int = 8, group_size: int = 16, policy: str = "rl.pt") -> dict:
    """Q4, Figs. fig:reward and fig:reward-point: each rollout's combined reward against the
    classifier's success probability of its predicted final frame, on training and held-out
    reset states, and (what the paper could not measure) against the simulator's verdict on
    executing the same actions. AUROC of the reward for predicting either label."""
    cfg = Config(**json.load(open(os.path.join(run, "config.json"))))
    wm = ActionConditionedWorldModel.load(os.path.join(run, "world_model.pt")).freeze()
    clf = load_classifier(os.path.join(run, "classifier.pt"))
    wam = WorldActionModel.load(os.path.join(run, policy)).eval()
    train_eps = split(ur5.load_episodes(os.path.join(run, "demos.npz")))[0]
    rng = np.random.default_rng(cfg.seed)
    splits = {"train": [resets_from(train_eps)[i] for i in rng.choice(len(train_eps), groups, replace=False)],
              "eval": held_out_resets(cfg.task, groups, cfg.eval_first_seed + 700_000, cfg.image_size,
                                      cameras=cfg.views)}
    lam_traj, lam_goal = cfg.lambdas
    out, panels = {}, []
    for name, resets in splits.items():
        roll = rollout.cross_model_rollout(wam, wm, resets, group_size, cfg.chunks, generator=torch.Generator().manual_seed(1),
                                           num_steps=cfg.unipc_steps, shift=cfg.shift, lam_traj=lam_traj, lam_goal=lam_goal)
        score = roll.rewards.sum(-1).flatten().numpy()
        prob = model_success(clf, roll, resets).flatten().numpy()
        truth = sim_outcomes(cfg.task, resets, roll.actions, cfg.image_size).flatten()
        out[name] = {"reward": score.tolist(), "p_success": prob.tolist(), "sim_success": truth.tolist(),
                     "auroc_reward_vs_classifier": auroc(score, prob > 0.5), "auroc_reward_vs_sim": auroc(score, truth),
                     "auroc_classifier_vs_sim": auroc(prob, truth), "classifier_success": float((prob > 0.5).mean()),
                     "sim_success_rate": float(truth.mean())}
        print(f"[q4] {name}: AUROC reward->classifier {out[name]['auroc_reward_vs_classifier']:.3f}, reward->simulator "
              f"{out[name]['auroc_reward_vs_sim']:.3f}, classifier->simulator {out[name]['auroc_classifier_vs_sim']:.3f}"
              f"  (classifier success {out[name]['classifier_success']:.2f}, simulator {out[name]['sim_success_rate']:.2f})",
              flush=True)
        ok = prob > 0.5
        panels.append(figure({"predicted success": (prob[ok], score[ok]), "predicted failure": (prob[~ok], score[~ok])},
                             f"{name}: reward vs classifier", "P(success)", "reward", kind="scatter"))
        panels.append(figure({"simulator success": (score[truth], None), "simulator failure": (score[~truth], None)},
                             f"{name}: reward by true outcome", "reward", "fraction", kind="hist"))
    save_row(panels[0::2] + [figure({"success": (np.array(out["train"]["reward"])[np.array(out["train"]["p_success"]) > 0.5], None),
                                      "failure": (np.array(out["train"]["reward"])[np.array(out["train"]["p_success"]) <= 0.5], None)},
                                     "train: reward by predicted outcome", "reward", "fraction", kind="hist")],
             os.path.join(run, "q4_model.png"))
    save_row(panels[1::2], os.path.join(run, "q4_sim.png"))
    _write(os.path.join(run, "q4.json"), out)
    return out


# ------------------------------------------------------------------------------------ figures (Pillow only)

COLORS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189)]


def _ticks(lo: float, hi: float, count: int = 5) -> list:
    """(value, label) of round ticks (1, 2 or 5 times a power of ten apart) inside [lo, hi]."""
    raw = (hi - lo) / count
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9)
    return [(k * step, f"{k * step:.6g}") for k in range(first, math.floor(hi / step + 1e-9) + 1)]


def figure(series: dict, title: str, xlabel: str, ylabel: str, kind: str = "line", size=(440, 300)):
    """A small chart as a Pillow image: ``series`` maps a label to (xs, ys); ``kind`` is "line",
    "scatter" or "hist" (then ys are ignored and xs are the values, 12 bins shared by all)."""
    from PIL import Image, ImageDraw

    W, H = size
    L, R, T, Bm = 62, 12, 26, 40
    img = Image.new("RGB", size, "white")
    d = ImageDraw.Draw(img)
    if kind == "hist":
        allv = np.concatenate([np.asarray(x, float) for x, _ in series.values()]) if series else np.zeros(1)
        edges = np.linspace(allv.min(), allv.max() + 1e-9, 13)
        series = {k: (edges[:-1] + np.diff(edges) / 2, np.histogram(np.asarray(x, float), edges)[0] / max(1, len(x)))
                  for k, (x, _) in series.items()}
    xs = np.concatenate([np.asarray(x, float) for x, _ in series.values()]) if series else np.zeros(1)
    ys = np.concatenate([np.asarray(y, float) for _, y in series.values()]) if series else np.zeros(1)
    ok = np.isfinite(xs) & np.isfinite(ys)
    x0, x1 = (xs[ok].min(), xs[ok].max()) if ok.any() else (0.0, 1.0)
    y0, y1 = (min(ys[ok].min(), 0.0) if kind == "hist" else ys[ok].min(), ys[ok].max()) if ok.any() else (0.0, 1.0)
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)
    px = lambda v: L + (v - x0) / (x1 - x0) * (W - L - R)  # noqa: E731
    py = lambda v: H - Bm - (v - y0) / (y1 - y0) * (H - T - Bm)  # noqa: E731
    d.rectangle([L, T, W - R, H - Bm], outline="black")
    for fx, label in _ticks(x0, x1):
        d.line([px(fx), H - Bm, px(fx), H - Bm + 3], fill="black")
        d.text((px(fx) - 10, H - Bm + 5), label, fill="black")
    for fy, label in _ticks(y0, y1):
        d.line([L - 3, py(fy), L, py(fy)], fill="black")
        d.text((4, py(fy) - 6), label, fill="black")
    d.text((L, 6), title, fill="black")
    d.text(((W + L) / 2 - 3 * len(xlabel), H - 16), xlabel, fill="black")
    d.text((4, T - 14), ylabel, fill="black")
    for n, (label, (x, y)) in enumerate(series.items()):
        col = COLORS[n % len(COLORS)]
        pts = [(px(a), py(b)) for a, b in zip(np.asarray(x, float), np.asarray(y, float)) if np.isfinite(a) and np.isfinite(b)]
        if kind == "line" and len(pts) > 1:
            d.line(pts, fill=col, width=2)
        for p in pts if kind != "hist" else []:
            d.ellipse([p[0] - 2.5, p[1] - 2.5, p[0] + 2.5, p[1] + 2.5], fill=col)
        if kind == "hist":
            bin_px = (W - L - R) / 12 * (edges[-1] - edges[0]) / (x1 - x0)
            step = bin_px / max(1, len(series))
            for p in pts:
                d.rectangle([p[0] - bin_px / 2 + n * step, p[1], p[0] - bin_px / 2 + (n + 1) * step, py(0)], fill=col)
        d.text((L + 6, T + 4 + 12 * n), label, fill=col)
    return img


def save_row(images: list, path: str) -> None:
    """Figures side by side in one PNG."""
    from PIL import Image

    row = Image.new("RGB", (sum(i.width for i in images), max(i.height for i in images)), "white")
    x = 0
    for im in images:
        row.paste(im, (x, 0))
        x += im.width
    row.save(path)


# ------------------------------------------------------------------------------------ the benchmark


def _timed(fn, repeat: int = 1) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def matmul_peak(n: int = 2048) -> float:
    """The machine's float32 matmul rate in GFLOP/s (the roofline the models are held against)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / _timed(lambda: a @ b, 10) / 1e9


def bench(run: str | None = None, cfg: Config | None = None) -> dict:
    """Speed claims measured side by side in one process (see the README's Results): batched vs
    per-member rollouts, the FPO update with the trunk cached vs recomputed, UniPC vs Euler on a
    learned WAM (with ``run``: a run directory holding sft.pt, world_model.pt and demos.npz),
    simulator frames/s with fast vs default visual settings, SFT throughput against matmul peak.
    ``cfg`` gives the model sizes (default: the full run's)."""
    cfg = (cfg or Config()).resolved()
    task = cfg.task
    torch.manual_seed(0)
    if run:
        wam, wm = WorldActionModel.load(os.path.join(run, "sft.pt")), ActionConditionedWorldModel.load(
            os.path.join(run, "world_model.pt")).freeze()
        demos = ur5.load_episodes(os.path.join(run, "demos.npz"))[:8]
    else:
        wam, wm = WorldActionModel(cfg.wam_config()), ActionConditionedWorldModel(cfg.wm_config()).freeze()
        demos = collect(task, 8, DEMO_SEED, "expert", cfg.image_size, cfg.views, log=lambda *a: None)
        wam.set_action_stats(np.concatenate([e["actions"] for e in demos]))
    wam.eval()
    resets, out = resets_from(demos), {}
    B, G, N = 2, 8, 2
    kw = dict(num_steps=cfg.unipc_steps, shift=cfg.shift)
    t_batched = _timed(lambda: rollout.cross_model_rollout(wam, wm, resets[:B], G, N, generator=torch.Generator(), **kw))
    t_loop = _timed(lambda: [rollout.cross_model_rollout(wam, wm, [r], 1, N, generator=torch.Generator(), **kw)
                             for r in resets[:B] for _ in range(G)])
    out["rollout_chunks_per_s"] = {"batched": B * G * N / t_batched, "per_member_loop": B * G * N / t_loop,
                                   "ratio": t_loop / t_batched}
    roll = rollout.cross_model_rollout(wam, wm, resets[:B], G, N, generator=torch.Generator().manual_seed(0), **kw)
    adv = reward.group_advantages(reward.suffix_returns(roll.rewards, cfg.gamma)).reshape(-1)
    wam.freeze_video()
    head = {k: v.clone() for k, v in wam.head.state_dict().items()}
    seconds = {}
    for reuse in (True, False):
        wam.head.load_state_dict(head)
        opt = torch.optim.AdamW(wam.action_parameters(), lr=cfg.rl_lr)
        seconds[reuse] = _timed(lambda: fpo_update(
            wam, roll, adv, opt, epochs=cfg.epochs, minibatch=16, clip_eps=cfg.clip_eps, max_grad_norm=cfg.max_grad_norm,
            max_log_ratio=cfg.max_log_ratio, generator=torch.Generator().manual_seed(0), reuse_trunk=reuse))
    wam.head.load_state_dict(head)
    out["fpo_update_s"] = {"trunk_reused": seconds[True], "recomputed": seconds[False],
                           "ratio": seconds[False] / seconds[True], "chunks": B * G * N, "epochs": cfg.epochs}
    if run:
        cond = wam.condition(np.stack([r.images for r in resets]), [r.instruction for r in resets])
        noise = torch.randn(len(resets), wam.dim, generator=torch.Generator().manual_seed(1))
        frozen, value = ~wam.mask, torch.zeros(len(resets), wam.dim)
        value[:, : wam.n_cond] = cond.latent
        vel = lambda z, t: wam.velocity(z, t, cond)  # noqa: E731
        with torch.no_grad():
            ref = unipc.unipc_sample(vel, noise, unipc.time_grid(200, cfg.shift), frozen_mask=frozen, frozen_value=value)
            err = lambda z: (z - ref)[:, wam.mask].pow(2).mean().sqrt().item()  # noqa: E731
            out["sampler_rms_error"] = {str(n): {
                "euler": err(unipc.euler_sample(vel, noise, unipc.time_grid(n, cfg.shift), frozen_mask=frozen,
                                                frozen_value=value)),
                "unipc2": err(unipc.unipc_sample(vel, noise, unipc.time_grid(n, cfg.shift), frozen_mask=frozen,
                                                 frozen_value=value))} for n in (5, 10, 20)}
    (fr, fs), (dr, ds) = ur5.sim_speed(task).values()
    out["sim_frames_per_s_per_view"] = {"fast": 1 / fs, "default": 1 / ds, "ratio": ds / fs,
                                        "render_only_fast": 1 / fr, "render_only_default": 1 / dr}
    model = WorldActionModel(cfg.wam_config())
    model.set_action_stats(np.concatenate([e["actions"] for e in demos]))
    data = Chunks(demos, cfg.latent_size)
    batch = data.wam_batch(np.arange(cfg.sft_batch) % len(data), model.video_times())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def sft_step():
        loss = model.sft_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        sft_step()
    step_s, peak = _timed(sft_step, 5), matmul_peak()
    gflops = counter.get_total_flops() / step_s / 1e9
    out["sft"] = {"samples_per_s": cfg.sft_batch / step_s, "step_s": step_s, "gflop_per_s": gflops,
                  "matmul_peak_gflop_per_s": peak, "fraction_of_peak": gflops / peak}
    return out


def print_bench(res: dict) -> None:
    r, f, s, t = res["rollout_chunks_per_s"], res["fpo_update_s"], res["sim_frames_per_s_per_view"], res["sft"]
    print(f"rollout (B*G = 16 members, 2 chunks): batched {r['batched']:.1f} chunks/s, per-member loop "
          f"{r['per_member_loop']:.1f} chunks/s, x{r['ratio']:.1f}")
    print(f"FPO update ({f['chunks']} chunks, {f['epochs']} epochs): trunk reused {f['trunk_reused']:.2f} s, "
          f"recomputed {f['recomputed']:.2f} s, x{f['ratio']:.1f}")
    for n, e in res.get("sampler_rms_error", {}).items():
        print(f"sampler at {n:>2s} NFE (RMS vs 200-step UniPC, learned WAM): Euler {e['euler']:.4f}, UniPC-2 {e['unipc2']:.4f}")
    print(f"simulator control step + 2 views at 64x64: fast {s['fast']:.0f}/s, MuJoCo default {s['default']:.0f}/s, "
          f"x{s['ratio']:.0f} (render only: {s['render_only_fast']:.0f} vs {s['render_only_default']:.0f} frames/s)")
    print(f"SFT: {t['samples_per_s']:.0f} samples/s, {t['gflop_per_s']:.1f} GFLOP/s = {t['fraction_of_peak']:.1%} of "
          f"the measured matmul peak {t['matmul_peak_gflop_per_s']:.0f} GFLOP/s")


# ------------------------------------------------------------------------------------ the CLI


def _config_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    for f in fields(Config):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None,
                       help=f"{f.metadata['help']} (default {f.default!r}; --tiny: {TINY.get(f.name, f.default)!r})")
    return p


def config_from(args, tiny: bool) -> Config:
    given = {f.name: getattr(args, f.name) for f in fields(Config) if getattr(args, f.name) is not None}
    base = Config(**{**TINY, "out": os.path.join("runs", "tiny")}) if tiny else Config()
    return replace(base, **given)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["eval"]:
        p = argparse.ArgumentParser(prog="train.py eval", description="Closed-loop evaluation of a WAM checkpoint "
                                    "(SFT or RL) in UR5Sim; the last line printed is one JSON object.")
        p.add_argument("--checkpoint", required=True, help="sft.pt or rl.pt of a run")
        p.add_argument("--episodes", type=int, default=50, help="number of episodes (default 50)")
        p.add_argument("--first-seed", type=int, default=EVAL_SEED,
                       help=f"first simulator seed (default {EVAL_SEED}: training uses seeds below {EVAL_SEED})")
        p.add_argument("--task", default=None, help="task (default: the one stored in the checkpoint)")
        p.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
        p.add_argument("--unipc-steps", type=int, default=10, help="UniPC steps (default 10)")
        p.add_argument("--shift", type=float, default=3.0, help="flow shift (default 3.0)")
        a = p.parse_args(argv[1:])
        if not os.path.isfile(a.checkpoint):
            p.error(f"--checkpoint {a.checkpoint!r}: no such file")
        task = a.task or torch.load(a.checkpoint, weights_only=True).get("task")
        if task not in ur5.TASKS:
            p.error(f"--task must be one of {ur5.TASKS} (the checkpoint does not name one)")
        res = evaluate(WorldActionModel.load(a.checkpoint), task, a.episodes, a.first_seed, seed=a.seed,
                       unipc_steps=a.unipc_steps, shift=a.shift)
        print(table({os.path.basename(a.checkpoint): res}))
        print(json.dumps(res))
        return res
    if argv[:1] == ["bench"]:
        p = argparse.ArgumentParser(prog="train.py bench", description="Speed measured side by side in one run; "
                                    "prints a table and writes it as JSON.")
        p.add_argument("--run", default=None, help="a run directory (sft.pt, world_model.pt, demos.npz) for the "
                       "sampler comparison on a learned WAM (default: untrained models, no sampler row)")
        p.add_argument("--out", default=os.path.join("runs", "bench.json"), help="JSON file (default runs/bench.json)")
        a = p.parse_args(argv[1:])
        res = bench(a.run)
        print_bench(res)
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
        return res
    if argv[:1] in (["q1"], ["q3"], ["q4"]):
        cmd = argv[0]
        doc = {"q1": "Q1: imagined vs world-model success at the SFT snapshots of a run (q1.json, q1.png).",
               "q3": "Q3: RL with the trajectory-only and goal-only rewards from a run's SFT model (q3.json, q3.png).",
               "q4": "Q4: reward vs predicted and true success of rollouts of a run's RL policy (q4.json, q4_*.png)."}
        p = argparse.ArgumentParser(prog=f"train.py {cmd}", description=doc[cmd])
        p.add_argument("--run", required=True, help="a finished run directory of 'python train.py'")
        if cmd == "q1":
            p.add_argument("--inits", type=int, default=20, help="held-out initial states (default 20)")
            p.add_argument("--per-init", type=int, default=5, help="paired rollouts per state (default 5)")
            p.add_argument("--chunks", type=int, default=5, help="chunks per rollout (default 5)")
        if cmd == "q4":
            p.add_argument("--groups", type=int, default=8, help="reset states per split (default 8)")
            p.add_argument("--group-size", type=int, default=16, help="rollouts per state (default 16)")
        a = p.parse_args(argv[1:])
        if not os.path.isfile(os.path.join(a.run, "config.json")):
            p.error(f"--run {a.run!r}: not a run directory (no config.json)")
        if cmd == "q1":
            return q1(a.run, a.inits, a.per_init, a.chunks)
        return q3(a.run) if cmd == "q3" else q4(a.run, a.groups, a.group_size)
    if argv[:1] == ["q2"]:
        p = _config_parser("train.py q2", "Q2: the full pipeline for several training seeds sharing data and "
                           "world model, plus the action-only baseline (q2.json).")
        p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default 0 1 2)")
        a = p.parse_args(argv[1:])
        cfg = config_from(a, False)
        out = cfg.out or os.path.join("runs", f"q2_{cfg.task}")
        try:
            cfg = replace(cfg, out=out).resolved()
        except ValueError as err:
            p.error(str(err))
        return q2(cfg, a.seeds, out)
    p = _config_parser("train.py", "The full pipeline (demonstrations, SFT, world model, RL, evaluation). "
                       "Subcommands (each has --help): eval, bench, q1, q2, q3, q4.")
    p.add_argument("--tiny", action="store_true", help="the smoke run: tiny data and models, under a minute on a 2-core CPU")
    p.add_argument("--resume", action="store_true", help="reuse finished stages in --out and continue RL from rl.pt")
    a = p.parse_args(argv)
    try:
        cfg = config_from(a, a.tiny).resolved()
    except ValueError as err:
        p.error(str(err))
    return run(cfg, resume=a.resume)


if __name__ == "__main__":
    main()
