"""Alg. 1 and the pipeline around it: demonstrations, SFT, the world model, RL, evaluation, the CLI.

Paper sections: Experimental Setup (demonstrations, 4:1 split, lowest-validation-loss checkpoint),
Closed-loop post-training (Alg. 1: rollouts, `eq:suffix-return`, `eq:group-advantage`, FPO on the
action head with `eq:clipped_fpo`), and the evaluation protocol (success, time, control steps).

    python train.py --tiny                  # the smoke run on a CPU
    python train.py [--task laptop]         # the full run (RL's update: FPO++, linear schedule, anchor)
    python train.py --objective fpo --rl-lr-schedule constant --lam-demo 0 --iterations 32   # the paper's update
    python train.py eval --checkpoint CKPT --eval-episodes 50
    torchrun --standalone --nproc_per_node=K train.py ...   # K processes (parallel.py)

The file reads in the order a run executes: the configuration, data, supervised training with
checkpoint selection, Algorithm 1, closed-loop evaluation, the pipeline ``run()`` and its CLI. The
experiments of the Results section (success classifier, Q1-Q4, benchmark, figures) live in
experiments.py, which nothing here imports.

Simulator seeds: demonstrations DEMO_SEED + i, play data PLAY_SEED + i, reset states (--resets)
RESET_SEED + i, SFT-policy executions POLICY_SEED + i, evaluation EVAL_SEED + i: disjoint (held out).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

import fpo
import parallel
import reward
import rollout
import ur5
from wam import FLOW_SHIFT, UNIPC_STEPS, Condition, WAMConfig, WorldActionModel
from world_model import ActionConditionedWorldModel, WMConfig

DEMO_SEED, PLAY_SEED, RESET_SEED, POLICY_SEED, EVAL_SEED = 0, 100_000, 200_000, 300_000, 1_000_000

# --objective: (the CFM losses the ratio comes from, the surrogate). The paper's FPO is one ratio per
# chunk, clipped; FPO++ makes two changes at once, and "probes" and "spo" make each alone.
OBJECTIVES = {"fpo": (fpo.action_cfm_loss, fpo.clipped_objective),
              "fpo++": (fpo.probe_cfm_losses, fpo.aspo_objective),
              "probes": (fpo.probe_cfm_losses, fpo.clipped_objective),
              "spo": (fpo.action_cfm_loss, fpo.aspo_objective)}


class RunError(ValueError):
    """A bad flag, run directory or stage file: the CLI prints it as a usage error."""


# The domains of the flags: (test, what the flag must be), checked before any work starts.
AT_LEAST_1, AT_LEAST_0 = (lambda v: v >= 1, ">= 1"), (lambda v: v >= 0, ">= 0")
POSITIVE = (lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
NON_NEGATIVE = (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def one_of(*choices):
    return (lambda v: v in choices, f"one of {', '.join(choices)}")


def _f(default, help, domain=(lambda v: True, "")):
    return field(default=default, metadata={"help": help, "domain": domain})


def _views(cameras: str) -> tuple:
    return tuple(c.strip() for c in cameras.split(",") if c.strip())


def _paths(text: str | None) -> list:
    """The paths of a comma-separated flag (``--critic A,B``, ``--init-from A,B``), in order."""
    return [path for path in (text or "").split(",") if path]


@dataclass
class Config:
    """Every hyperparameter of a run; each is the command-line flag of the same name."""

    task: str = _f("laptop", "task", one_of(*ur5.TASKS))
    out: str = _f("", "run directory (default runs/<task>, runs/tiny for --tiny)")
    seed: int = _f(0, "training seed (SFT init and minibatches, RL sampling, evaluation sampling)", AT_LEAST_0)
    device: str = _f("auto", "torch device: auto (CUDA when available, else CPU), cpu, cuda or cuda:N")
    # data
    demos: int = _f(0, "expert demonstrations (0: the paper's count for the task: 40/200/150/100)",
                    (lambda v: v == 0 or v >= 5, "0 or >= 5 (the 4:1 split must leave validation episodes)"))
    play_episodes: int = _f(480, "world-model play episodes (perturbed-expert and random actions)",
                            (lambda v: v >= 5, ">= 5 (the 4:1 split must leave validation episodes)"))
    image_size: int = _f(64, "camera image size of the simulator", (lambda v: 8 <= v <= 1024, "in [8, 1024]"))
    cameras: str = _f("front", "camera views the models see, comma-separated", (
        lambda v: bool(_views(v)) and all(c in ur5.CAMERAS for c in _views(v)), f"names from {', '.join(ur5.CAMERAS)}"))
    # the world-action model and SFT
    latent_size: int = _f(32, "WAM video latent (normalised pixels); also the world model's frame size", AT_LEAST_1)
    wam_width: int = _f(128, "WAM video trunk width", AT_LEAST_1)
    wam_depth: int = _f(4, "WAM video trunk blocks", AT_LEAST_1)
    head_width: int = _f(96, "WAM action head width", AT_LEAST_1)
    head_depth: int = _f(2, "WAM action head blocks", AT_LEAST_1)
    sft_steps: int = _f(2000, "SFT steps", AT_LEAST_1)
    sft_batch: int = _f(32, "SFT batch size", AT_LEAST_1)
    sft_lr: float = _f(3e-4, "SFT learning rate (AdamW, cosine decay)", POSITIVE)
    val_every: int = _f(250, "steps between validation losses (checkpoint selection)", AT_LEAST_1)
    snapshot_every: int = _f(500, "SFT steps between kept snapshots sft_step<k>.pt (for Q1; 0: none)", AT_LEAST_0)
    # the world model: pretrained once, shared by runs that differ only in --seed (unless it sees the SFT policy)
    wm_seed: int = _f(0, "world model init and minibatch seed", AT_LEAST_0)
    policy_episodes: int = _f(160, "episodes of the SFT policy in the simulator, before RL, added to the world "
                              "model's training data (so W has seen the states RL starts from; 0: none)", AT_LEAST_0)
    wm_sample_steps: int = _f(0, "0: a regression world model (the conditional mean); K: a generative one (flow "
                              "matching) sampled in K UniPC steps (its training depends only on K > 0, so "
                              "--init-from reuses it at another K)", AT_LEAST_0)
    wm_change_std: float = _f(0.0, "generative world model: 0, a flow over the frames; s > 0, over their change "
                              "from the current frame / s, preconditioned as EDM does (s about the change's std: "
                              "0.12 on the laptop's play clips)", AT_LEAST_0)
    wm_noise: str = _f("member", "generative world model in RL: member (each trajectory draws its own sampling noise) "
                       "or group (one draw per chunk for a group's G members, so that their consequences differ by "
                       "their actions alone; not in the paper; it gains 4.9 points on member with the flow over "
                       "the change, docs/results.md)", one_of("member", "group"))
    wm_samples: int = _f(1, "generative world model in RL: each chunk's reward averaged over S sampled consequences of "
                         "its actions from the same history (the first becomes the next observation; not in the "
                         "paper; at 4 the reward's ranking of the truth moves by under 0.04 either way, "
                         "docs/results.md)", AT_LEAST_1)
    wm_arch: str = _f(WMConfig.arch, "world model network: unet (convolutional) or patch (a transformer over patches, "
                      "blurred where pixels change, docs/results.md)", one_of("patch", "unet"))
    wm_patch: int = _f(WMConfig.patch, "world model patch (pixels; --wm-arch patch)", AT_LEAST_1)
    wm_width: int = _f(WMConfig.width, "world model width (unet: channels at full resolution; 32 and 48 measured "
                       "against 40 in docs/results.md)", AT_LEAST_1)
    wm_depth: int = _f(WMConfig.depth, "world model blocks (unet: per resolution)", AT_LEAST_1)
    wm_history: int = _f(WMConfig.history_frames, "world model: past frames (1 / frame_hz apart) it sees beside the "
                         "current one, so that it can tell how the arm and the lid were moving (DIAMOND stacks 4 "
                         "frames in all; 3 measured against 1 in docs/results.md)", AT_LEAST_0)
    wm_coords: int = _f(1, "unet world model: 1 adds each pixel's row and column as two input channels (CoordConv, "
                        "Liu et al. 2018), so that the poses, which reach every pixel alike through the group norms, "
                        "can say where the arm goes; 0: none, as --wm-arch patch needs (not in the paper; measured "
                        "in docs/results.md)",
                        (lambda v: v in (0, 1), "0 or 1"))
    wm_change_weight: float = _f(WMConfig.change_weight, "world model loss: extra weight of a pixel per unit of its "
                                 "change from the current frame (normalised units), so that the few pixels the arm "
                                 "and the lid move are not outweighed by a static table (not in the paper; 1, 10 and 30 "
                                 "measured against 3 in docs/results.md)",
                                 AT_LEAST_0)
    wm_steps: int = _f(6000, "world model training steps", AT_LEAST_1)
    wm_batch: int = _f(32, "world model batch size", AT_LEAST_1)
    wm_lr: float = _f(3e-4, "world model learning rate", POSITIVE)
    wm_ema: float = _f(0.0, "world model: decay of an exponential moving average of its weights, which is then "
                       "what is validated and kept, the trained weights' best beside it (not in the paper; 0: the "
                       "trained weights; at 0.999 the pixels are the default's and the reward ranks worse, "
                       "docs/results.md)",
                       (lambda v: 0 <= v < 1, "in [0, 1)"))
    wm_unroll: int = _f(1, "world-model calls per training example: each after the first sees the model's own "
                        "prediction of the one before as its frames, as in a rollout (the pushforward trick; "
                        "regression only; not in the paper; 1: every call sees recorded frames)", AT_LEAST_1)
    # RL (Alg. 1): the paper's values, except where a help says why not (measured with the simulator as W).
    # The update is not the paper's: its FPO at a constant rate learns and then loses it even with a
    # perfect world model (Q2 over three training seeds), where FPO++, the linear schedule and the
    # demonstration anchor over 64 iterations hold the gain.
    rl_seed: int = _f(0, "RL's own seed (reset draws, rollout and FPO noise) beside --seed: runs that differ only "
                      "in it repeat RL from the same SFT model and world model (0: RL seeded by --seed alone)", AT_LEAST_0)
    iterations: int = _f(64, "RL iterations (rollout + update; with the linear schedule the last ones take small "
                         "steps; without --lam-demo, 64 lose what 32 gain, docs/results.md)", AT_LEAST_1)
    resets: int = _f(0, "D_reset: 0 for the training demonstrations' first frames, N for N simulator states (with "
                     "the expert's final frame as goal; 256 lose to 0 with the simulator as W, docs/results.md)",
                     AT_LEAST_0)
    goal_image: str = _f("frame", "I_g*: the reset's final expert frame, or (learned world model) model: the world "
                         "model's own prediction of that episode's actions (not better in RL with the U-Net, "
                         "docs/results.md)", one_of("frame", "model"))
    groups: int = _f(8, "B: groups (reset states) per iteration", AT_LEAST_1)
    group_size: int = _f(16, "G: trajectories per group", (lambda v: v >= 2, ">= 2 (one has no relative advantage)"))
    chunks: int = _f(5, "N: chunks per trajectory", AT_LEAST_1)
    gamma: float = _f(0.95, "discount of the suffix return", (lambda v: 0 <= v <= 1, "in [0, 1]"))
    adv_scale: str = _f("group", "what divides R - group mean: group (each group's std, the paper's) or batch (one "
                        "std per chunk over all groups; not in the paper)", one_of("group", "batch"))
    adv_sign: str = _f("both", "advantages FPO follows: both (the paper's) or positive (negative ones set to 0, not in "
                       "the paper: the update pulls toward the better members and never pushes away from the worse)",
                       one_of("both", "positive"))
    objective: str = _f("fpo++", "the update's objective: fpo (the paper's: one ratio per chunk, clipped) or fpo++ (one "
                        "ratio per probe, clipped where A > 0 and SPO's pull-back where A < 0; not in the paper: with "
                        "the linear schedule and --lam-demo 0.5 over 64 iterations it gains 19.8 points on the paper's "
                        "update (fpo, a constant rate, no anchor, 32 iterations) with the simulator as W, Q2 in "
                        "docs/results.md); FPO++'s two changes apart: probes (one ratio per probe, clipped) or spo "
                        "(one ratio per chunk, SPO's pull-back where A < 0)", one_of(*OBJECTIVES))
    probes: int = _f(4, "Q: FPO time-noise probes per chunk", AT_LEAST_1)
    clip_eps: float = _f(0.2, "FPO clip epsilon", (lambda v: 0 < v < 1, "in (0, 1)"))
    epochs: int = _f(2, "E: passes over the stored chunks per iteration", AT_LEAST_1)
    minibatch: int = _f(64, "chunks per FPO minibatch", AT_LEAST_1)
    rl_lr: float = _f(3e-5, "action-head learning rate (AdamW; at 1e-5 the policy hardly moves)", POSITIVE)
    rl_lr_schedule: str = _f("linear", "the RL learning rate over the iterations: constant (the paper names no "
                             "schedule) or linear: --rl-lr at iteration 1, decaying to 0 at --iterations (cleanrl's "
                             "anneal_lr; not in the paper; with fpo++ and the anchor it holds what the first iterations "
                             "gain, docs/results.md)", one_of("constant", "linear"))
    max_grad_norm: float = _f(5.0, "gradient-norm clip", POSITIVE)
    max_log_ratio: float = _f(5.0, "straight-through clamp of the FPO log-ratio", POSITIVE)
    stop_cfm_growth: float = _f(0.0, "end RL before the first iteration whose loss_old (the action head's CFM loss on "
                                "its fresh samples) exceeds this times iteration 1's, keeping the policy before it "
                                "(not in the paper; docs/results.md; 0: never)",
                                (lambda v: v == 0 or v > 1, "0 or > 1"))
    target_kl: float = _f(0.0, "stop an iteration's FPO minibatch steps at the first whose approx KL to the rollout "
                          "policy exceeds this (cleanrl's target_kl; not in the paper; 0: never)", NON_NEGATIVE)
    lam_demo: float = _f(0.5, "weight of the action head's CFM loss on a minibatch of training demonstrations, added to "
                         "every FPO step: it holds the policy near the data the world model was trained on (PPO-ptx's "
                         "pretraining term; not in the paper; 0.5 measured against 1, docs/results.md; 0: none)",
                         NON_NEGATIVE)
    world_model: str = _f("learned", "the world model of RL: learned (the paper's), or sim: the simulator itself as "
                          "a perfect world model (an oracle)", one_of("learned", "sim"))
    critic: str = _f("", "other world_model.pt files, comma-separated (e.g. other --wm-seed's): each chunk's reward "
                     "loses lam_unc x their mean disagreement with W's consequence (not in the paper)")
    lam_unc: float = _f(1.0, "weight of the critics' disagreement (pixel MSE per frame, the reward's unit)", NON_NEGATIVE)
    reward: str = _f("goal", "reward: goal (the goal term alone), traj or combined (the paper's, which even with the "
                     "simulator as world model is won by not moving: docs/results.md)", one_of("traj", "goal", "combined"))
    lam_traj: float = _f(1.0, "lambda_traj of the combined reward", NON_NEGATIVE)
    lam_goal: float = _f(5.0, "lambda_goal of the combined reward (= N: the goal term, paid once, weighs as "
                         "much as the N trajectory terms)", NON_NEGATIVE)
    unipc_steps: int = _f(UNIPC_STEPS, "UniPC steps of the WAM sampler", AT_LEAST_1)
    shift: float = _f(FLOW_SHIFT, "flow shift of the sampler's time grid", POSITIVE)
    # evaluation
    eval_episodes: int = _f(50, "closed-loop evaluation episodes in UR5Sim per checkpoint", AT_LEAST_1)
    eval_first_seed: int = _f(EVAL_SEED, "first held-out evaluation seed", AT_LEAST_0)

    def resolved(self) -> "Config":
        """A copy with the defaults that depend on other fields filled in (demos, out, device),
        after every field's domain is checked: a bad flag fails here, before any work starts."""
        cfg = replace(self)
        for f in fields(cfg):
            want, value = type(f.default), getattr(cfg, f.name)
            if want is float and type(value) is int:
                setattr(cfg, f.name, value := float(value))
            if type(value) is not want:
                _bad(f.name, value, f"a {want.__name__}")
            ok, what = f.metadata["domain"]
            if not ok(value):
                _bad(f.name, value, what)
        if not any(cfg.lambdas):
            _bad(f"lam_{'goal' if cfg.reward == 'goal' else 'traj'}", 0.0, f"> 0 for --reward {cfg.reward}")
        if cfg.goal_image == "model" and cfg.world_model == "sim":
            _bad("goal_image", "model", "frame with --world-model sim (no learned model to imagine the goal)")
        if cfg.wm_unroll > 1 and cfg.wm_sample_steps:
            _bad("wm_unroll", cfg.wm_unroll, "1 with --wm-sample-steps > 0 (a generative model is not unrolled)")
        if cfg.wm_coords and cfg.wm_arch == "patch":
            _bad("wm_coords", cfg.wm_coords, "0 with --wm-arch patch (the coordinates are input channels of the U-Net; "
                 "the transformer has position embeddings)")
        if cfg.wm_change_std and not cfg.wm_sample_steps:
            _bad("wm_change_std", cfg.wm_change_std, "0 without --wm-sample-steps (it sets a generative model's flow)")
        for name, plain in (("wm_noise", "member"), ("wm_samples", 1)):
            if getattr(cfg, name) != plain and (not cfg.wm_sample_steps or cfg.world_model == "sim"):
                _bad(name, getattr(cfg, name), f"{plain} without a learned generative world model "
                     "(--wm-sample-steps > 0: nothing else draws noise)")
        cfg.device = str(parallel.device(cfg.device) or _bad(
            "device", cfg.device, "auto, cpu, or cuda / cuda:N where torch sees that CUDA device"))
        try:  # the models' own checks (patch, heads), before any work
            cfg.wam_config(), cfg.wm_config()
        except ValueError as err:
            raise RunError(f"--latent-size, --wam-width, --head-width, --wm-patch, --wm-width or --wm-coords: "
                           f"{err}") from None
        for path in cfg.critics:  # refused now, not after SFT and W
            if cfg.world_model == "sim" or not os.path.isfile(path):
                _bad("critic", cfg.critic, "existing world_model.pt files, and only with a learned world model")
            if not cfg.wm_config().accepts_critic(WMConfig(**read_checkpoint(path, ActionConditionedWorldModel)["config"])):
                _bad("critic", path, "a regression world model with this run's image size, cameras, frames and history")
        cfg.demos, cfg.out = cfg.demos or ur5.DEMOS[cfg.task], cfg.out or os.path.join("runs", cfg.task)
        return cfg

    @property
    def lambdas(self):
        return {"traj": (self.lam_traj, 0.0), "goal": (0.0, self.lam_goal)}.get(self.reward, (self.lam_traj, self.lam_goal))

    @property
    def wm_generative(self) -> bool:  # what training depends on; the steps are only how RL samples it
        return self.wm_sample_steps > 0

    @property
    def views(self) -> tuple:
        return _views(self.cameras)

    @property
    def critics(self) -> list:
        return _paths(self.critic)

    def wam_config(self) -> WAMConfig:
        return WAMConfig(image_size=self.image_size, latent_size=self.latent_size, width=self.wam_width, depth=self.wam_depth,
                         head_width=self.head_width, head_depth=self.head_depth, cameras=self.views)

    def wm_config(self) -> WMConfig:
        return WMConfig(image_size=self.latent_size, arch=self.wm_arch, patch=self.wm_patch, width=self.wm_width,
                        depth=self.wm_depth, history_frames=self.wm_history, coords=bool(self.wm_coords),
                        cameras=self.views, generative=self.wm_generative,
                        sample_steps=max(1, self.wm_sample_steps), change_std=self.wm_change_std,
                        change_weight=self.wm_change_weight)


# The paper's update: FPO at a constant rate without the anchor (with --iterations 32, the default then).
PAPER_UPDATE = dict(objective="fpo", rl_lr_schedule="constant", lam_demo=0.0)

# A record (config.json, stages.json) made before a field existed holds that field's value of the
# time: its default then, today's but for these. The first six: the world model before the U-Net;
# the next two: before the coordinates (and c = 3) joined the U-Net, which was 32 channels wide then;
# the last three: the paper's update, the default before FPO++, the schedule and the anchor.
FORMER_DEFAULTS = dict(wm_arch="patch", wm_width=128, wm_depth=4, wm_steps=5000, play_episodes=160, policy_episodes=0,
                       wm_coords=0, wm_change_weight=10.0, **PAPER_UPDATE)


def recorded(record: dict) -> dict:
    """Every setting of a run's record, each field it lacks at the value it had before that field existed."""
    return {**asdict(Config()), **FORMER_DEFAULTS, **record}


# The smoke run: a handful of laptop demonstrations and models that train in seconds.
TINY = dict(demos=10, play_episodes=20, policy_episodes=5, wam_width=64, wam_depth=2, head_width=64, head_depth=1,
            sft_steps=500, sft_batch=16, sft_lr=1e-3, val_every=100, wm_width=8, wm_depth=1, wm_steps=500,
            wm_batch=16, wm_lr=1e-3, iterations=3, groups=2, group_size=4, chunks=3, epochs=1, minibatch=8,
            eval_episodes=10, snapshot_every=0)


def _bad(name: str, value, what: str):
    raise RunError(f"--{name.replace('_', '-')} must be {what}, got {value!r}")


# ------------------------------------------------------------------------------------ files that survive a kill

def write_json(path: str, obj) -> None:
    if parallel.is_main():  # here and below: with several processes, rank 0 alone writes
        ur5.atomic_write(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


# What each kind of checkpoint holds: (its config class, what to call it in an error).
KINDS = {WorldActionModel: (WAMConfig, "a policy (sft.pt, rl.pt)"),
         ActionConditionedWorldModel: (WMConfig, "a world model (world_model.pt)")}


def save_model(path: str, model, **extra) -> None:
    """Kind, config and weights (normalisation statistics included) plus ``extra``, atomically."""
    if parallel.is_main():
        ur5.atomic_write(path, lambda f: torch.save({"kind": type(model).__name__, "config": asdict(model.config),
                                                     "state_dict": model.state_dict(), **extra}, f))


def read_checkpoint(path: str, kind: type) -> dict:
    """The dict in a checkpoint of ``kind``; a missing, truncated, foreign or other-kind file is an
    error that says what the file is and what was expected."""
    want = KINDS[kind][1] if kind in KINDS else f"a {kind.__name__}"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file (expected {want})")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for truncated, empty or random bytes
        raise RunError(f"{path} is not a readable checkpoint (empty, truncated or not written by torch.save: "
                       f"{type(err).__name__}); expected {want}") from None
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind.__name__ or "state_dict" not in ckpt:
        found = f"a {ckpt['kind']}" if isinstance(ckpt, dict) and "kind" in ckpt else "no checkpoint of this project"
        raise RunError(f"{path} holds {found}, expected {want}")
    return ckpt


def load_model(path: str, kind: type, device="cpu"):
    ckpt = read_checkpoint(path, kind)
    model = kind(KINDS[kind][0](**ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.to(device)


def load_world_model(cfg: Config, path: str) -> ActionConditionedWorldModel:
    """A run's frozen world model, a generative one sampled in the run's --wm-sample-steps (which
    may differ from those of the run that trained it)."""
    wm = load_model(path, ActionConditionedWorldModel, cfg.device).freeze()
    if wm.config.generative:
        wm.config.sample_steps = cfg.wm_sample_steps
    return wm


class Log:
    """Appends one JSON object per line to ``metrics.jsonl`` (progress goes to stdout). A line
    torn by a kill gets its newline before the next record, so two records never merge."""

    def __init__(self, out: str):
        os.makedirs(out, exist_ok=True)
        self.path = os.path.join(out, "metrics.jsonl") if parallel.is_main() else os.devnull  # rank 0 alone writes

    def __call__(self, stage: str, **row):
        with open(self.path, "a+b") as f:
            torn = f.seek(0, os.SEEK_END) > 0 and f.seek(-1, os.SEEK_END) >= 0 and f.read(1) != b"\n"
            f.write((b"\n" if torn else b"") + (json.dumps({"stage": stage, **row}) + "\n").encode())


def read_metrics(path: str, stage: str | None = None) -> list:
    """The records of a ``metrics.jsonl`` (of one ``stage``), skipping lines torn by a kill."""
    rows, torn = [], 0
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                torn += int(bool(line.strip()))
    if torn:
        print(f"{path}: skipped {torn} torn line(s)", file=sys.stderr)
    return [r for r in rows if stage is None or r.get("stage") == stage]


def _eta(start: float, done: int, total: int) -> str:
    el = time.time() - start
    return f"{el:6.1f}s elapsed, ETA {el / max(done, 1) * (total - done):6.1f}s"


# ------------------------------------------------------------------------------------ data


def split(episodes: list):
    """The paper's 4:1 train/test split, by episode (every fifth episode is held out)."""
    return [e for i, e in enumerate(episodes) if i % 5 != 4], [e for i, e in enumerate(episodes) if i % 5 == 4]


# ------------------------------------------------------------------------------------ supervised training


def fit(name: str, model, train_loss, val_loss, n_train: int, n_val: int, steps: int, batch: int, lr: float,
        val_every: int, ckpt: str, seed: int, log: Log, extra: dict | None = None, snapshot_every: int = 0,
        ema: float = 0.0) -> float:
    """AdamW with warm-up and cosine decay on ``train_loss(indices, generator)``; every
    ``val_every`` steps the mean ``val_loss`` over 8 fixed batches (fixed noise too) decides the
    checkpoint: the lowest validation loss is kept (the paper's selection), with the whole
    training's wall time as ``train_s``. The best so far lives
    in ``ckpt + ".partial"`` and becomes ``ckpt`` when training ends, so ``ckpt`` exists only for a
    finished stage. Every ``snapshot_every`` steps the weights are kept as ``<ckpt stem>_step<k>.pt``.
    With ``ema`` = d > 0 an exponential moving average of the weights (decay min(d, (1 + k) / (10 + k))
    at step k, so early steps are not held at the initial weights) is what is validated and kept,
    and the trained weights' own validation loss is logged beside it (``val_loss_raw``), their best
    kept as ``<ckpt stem>_trained.pt`` so that the two can be compared.
    Several processes (parallel.py) train on slices of the same minibatches, each with its own noise."""
    rng, g = np.random.default_rng(0), torch.Generator().manual_seed(seed)
    g_noise = g if parallel.world() == 1 else torch.Generator().manual_seed(seed * 1_000_003 + parallel.rank())
    step_loss, mine = parallel.data_parallel(model, train_loss), parallel.share(batch)
    val_idx = [rng.integers(0, n_val, batch) for _ in range(8)]
    params = [p for p in model.parameters() if p.requires_grad]
    avg = [p.detach().clone() for p in params] if ema else None
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * s / steps)))
    best, best_raw, start = math.inf, math.inf, time.time()
    for step in range(1, steps + 1):
        model.train()
        loss = step_loss(torch.randint(n_train, (batch,), generator=g)[mine.start: mine.stop].numpy(), g_noise)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"[{name}] the training loss is {loss.item()} at step {step}; nothing more is saved")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if avg:  # every process took the same step, so the averages agree too
            torch._foreach_lerp_(avg, [p.detach() for p in params], 1 - min(ema, (1 + step) / (10 + step)))
        if snapshot_every and step % snapshot_every == 0:
            save_model(f"{os.path.splitext(ckpt)[0]}_step{step}.pt", model, step=step, **(extra or {}))
        if step % val_every == 0 or step == steps:
            model.eval()
            with torch.no_grad():
                loss, raw = parallel.total(loss) / parallel.world(), {}
                if avg:  # the trained weights' own loss; then the average stands in for them until it is kept
                    raw["val_loss_raw"] = _validate(val_loss, val_idx)
                    if raw["val_loss_raw"] < best_raw:
                        best_raw = raw["val_loss_raw"]
                        save_model(f"{os.path.splitext(ckpt)[0]}_trained.pt", model, step=step, val_loss=best_raw,
                                   **(extra or {}))
                    trained = [p.detach().clone() for p in params]
                    torch._foreach_copy_(params, avg)
                val = _validate(val_loss, val_idx)
                if val < best:
                    best = val
                    save_model(f"{ckpt}.partial", model, step=step, val_loss=val, **(extra or {}))
                if avg:
                    torch._foreach_copy_(params, trained)
            print(f"[{name}] step {step:5d}/{steps}  loss {loss.item():.4f}  val {val:.4f}  best {best:.4f}  "
                  + (f"(trained weights {raw['val_loss_raw']:.4f})  " if raw else "") + _eta(start, step, steps), flush=True)
            log(name, step=step, loss=loss.item(), val_loss=val, best_val_loss=best, **raw, elapsed_s=time.time() - start)
    if not math.isfinite(best):
        raise FloatingPointError(f"[{name}] no finite validation loss in {steps} steps; nothing was saved")
    if parallel.is_main():  # the training time travels with the file, into the runs that link it (--init-from)
        kept = torch.load(f"{ckpt}.partial", map_location="cpu", weights_only=True)
        ur5.atomic_write(f"{ckpt}.partial", lambda f: torch.save({**kept, "train_s": time.time() - start}, f))
        os.replace(f"{ckpt}.partial", ckpt)
    parallel.barrier()
    return best


def _validate(val_loss, val_idx: list) -> float:
    """The mean of ``val_loss`` over the fixed batches, split over the processes, their sum agreed by all."""
    val = np.sum([val_loss(val_idx[i], torch.Generator().manual_seed(1000 + i)).item()
                  for i in parallel.share(len(val_idx))])
    return parallel.total(torch.tensor(val, dtype=torch.float64)).item() / len(val_idx)


def train_wam(cfg: Config, train_eps, val_eps, log: Log, video: bool = True) -> WorldActionModel:
    """SFT: joint flow matching of video and actions on the training demonstrations (``sft.pt``);
    ``video=False`` trains the same model without its video stream, the pi0-style action-only
    baseline of the experiments (``action_only.pt``)."""
    torch.manual_seed(cfg.seed)
    model = WorldActionModel(replace(cfg.wam_config(), **({} if video else {"future_frames": 0})))
    model.set_action_stats(np.concatenate([e["actions"] for e in train_eps]))
    model.to(cfg.device)
    tr, va = rollout.Chunks(train_eps, model.config, cfg.wm_config()), rollout.Chunks(val_eps, model.config, cfg.wm_config())
    name = "sft" if video else "action_only"
    times, path = model.video_times(), os.path.join(cfg.out, f"{name}.pt")
    fit(name, model, lambda idx, g: model.sft_loss(tr.wam_batch(idx, times), generator=g),
        lambda idx, g: model.sft_loss(va.wam_batch(idx, times), generator=g), len(tr), len(va),
        cfg.sft_steps, cfg.sft_batch, cfg.sft_lr, cfg.val_every, path, cfg.seed, log,
        {"task": cfg.task, "seed": cfg.seed}, cfg.snapshot_every if video else 0)
    return load_model(path, WorldActionModel, cfg.device)


def train_world_model(cfg: Config, train_eps, val_eps, log: Log) -> ActionConditionedWorldModel:
    """The world model on demonstrations and play data; frozen from here on."""
    torch.manual_seed(cfg.wm_seed + 1)
    model = ActionConditionedWorldModel(cfg.wm_config())
    tr, va = rollout.Chunks(train_eps, cfg.wam_config(), model.config), rollout.Chunks(val_eps, cfg.wam_config(), model.config)
    model.set_pose_stats(tr.poses)
    model.to(cfg.device)
    path, wcfg = os.path.join(cfg.out, "world_model.pt"), model.config
    calls = lambda data, idx: [data.wm_batch(idx, wcfg, k * wcfg.frames) for k in range(cfg.wm_unroll)]  # noqa: E731
    fit("world_model", model, lambda idx, g: model.rollout_loss(calls(tr, idx), g),
        lambda idx, g: model.rollout_loss(calls(va, idx), g), len(tr), len(va),
        cfg.wm_steps, cfg.wm_batch, cfg.wm_lr, cfg.val_every, path, cfg.wm_seed, log, {"task": cfg.task},
        ema=cfg.wm_ema)
    return load_world_model(cfg, path)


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
               reuse_trunk: bool = True, target_kl: float = 0.0, objective: str = "fpo",
               max_loss_old: float = math.inf, demo_loss=None, lam_demo: float = 0.0) -> dict:
    """Alg. 1 lines 12-18: E epochs of minibatch updates of theta_a with `eq:clipped_fpo`, the
    ratio `eq:action_fpo_ratio` from the stored probes, L_old fixed from before the update
    (``objective``: a key of ``OBJECTIVES``). If L_old's mean exceeds
    ``max_loss_old`` nothing is updated and the result says ``stopped``. A
    non-finite loss or gradient stops the update before the step that would use it; a ``target_kl``
    > 0 ends it before the first minibatch (after the first) whose approx KL exceeds it.
    ``demo_loss()``: this process's share of the demonstration anchor's loss, added to every step
    at weight ``lam_demo`` (``--lam-demo``). Several
    processes (parallel.py) draw minibatches over all their chunks, each computes the objective's
    share of its own rows, and the gradients are summed: all take one process's step."""
    z = roll.z.reshape(-1, wam.dim)
    lo, n_all = parallel.rank() * len(z), parallel.world() * len(z)  # every process holds as many chunks
    tau, eps, Q = roll.probe_tau, roll.probe_eps, roll.probe_tau.shape[1]
    cache = trunk_cache(wam, z, tau, eps, roll.cond) if reuse_trunk else None

    cfm, surrogate = OBJECTIVES[objective]

    def loss(rows):
        cond = roll.cond[rows].repeat(Q)
        flat = (rows[:, None] * Q + torch.arange(Q)).reshape(-1)
        trunk_out = None if cache is None else (cache[0][flat], cache[1][flat])
        return cfm(lambda zq, t: wam.velocity(zq, t, cond, trunk_out=trunk_out),
                   z[rows], tau[rows], eps[rows], wam.mask, wam.action_mask)

    with torch.no_grad():
        loss_old = torch.cat([loss(rows) for rows in torch.arange(len(z)).split(minibatch)])
    if (mean_old := parallel.cat(loss_old).mean().item()) > max_loss_old:
        return {"loss_old": mean_old, "fpo_steps": 0, "stopped": True}
    diags, params, far = [], wam.action_parameters(), False
    for epoch in range(epochs):
        for batch in torch.randperm(n_all, generator=generator).split(minibatch):
            rows = batch[(batch >= lo) & (batch < lo + len(z))] - lo
            opt.zero_grad(set_to_none=True)
            rho, step_loss = torch.ones((0, *loss_old.shape[1:])), torch.zeros(())
            if len(rows):
                rho = fpo.fpo_ratio(loss_old[rows], loss(rows), max_log_ratio)
                step_loss = -surrogate(rho, adv[rows], clip_eps) * (len(rows) / len(batch))
            if demo_loss is not None:
                demo = demo_loss()
                step_loss = step_loss + lam_demo * demo
            if step_loss.requires_grad:
                step_loss.backward()
            parallel.sum_gradients(params)
            rho, adv_b = (torch.cat(x) for x in zip(*parallel.gather([(rho.detach(), adv[rows])])))  # all rows
            diag = fpo.fpo_diagnostics(rho, adv_b, clip_eps)  # over all rows: every process stops alike
            if far := bool(target_kl and diags and diag["approx_kl"] > target_kl):
                break
            J = surrogate(rho, adv_b, clip_eps)
            grad_norm = torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            if not (torch.isfinite(J) and torch.isfinite(grad_norm)):
                raise FloatingPointError(f"FPO epoch {epoch + 1}: objective {J.item()}, gradient norm "
                                         f"{grad_norm.item()}; the update stops before using them")
            opt.step()
            diags.append({**diag, "objective": J.item(), "grad_norm": grad_norm.item(),
                          **({} if demo_loss is None else {"demo_loss": parallel.total(demo.detach()).item()})})
        if far:
            break
    out = {k: float(np.mean([d[k] for d in diags])) for k in diags[0]}
    out.update(ratio_min=min(d["ratio_min"] for d in diags), ratio_max=max(d["ratio_max"] for d in diags),
               loss_old=mean_old, fpo_steps=len(diags))
    return out


def rl_iteration(cfg: Config, wam, world_model, resets: list, opt, it: int, reuse_trunk: bool = True,
                 on_rollout=None, critics: tuple = (), max_loss_old: float = math.inf, demos=None):
    """One pass of Alg. 1; everything random is seeded by (seed, rl_seed, iteration), so a resumed run
    repeats the uninterrupted one. ``on_rollout(roll, resets)`` may add metrics (the experiments'
    model-space success); ``max_loss_old``: see ``fpo_update``; ``demos``: the training
    demonstrations' ``rollout.Chunks``, which ``cfg.lam_demo`` > 0 needs. Returns (metrics, rollout).
    With several processes (parallel.py) each rolls out its block of the groups; the metrics are over all."""
    anchor = demo_anchor(cfg, wam, demos, it)  # refuses a missing demonstration set before the rollout
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + it + (cfg.rl_seed << 40))
    pick = np.random.default_rng([cfg.seed, it, cfg.rl_seed]).choice(len(resets), cfg.groups, replace=len(resets) < cfg.groups)
    chosen, t0 = [resets[i] for i in pick], time.time()
    for group in opt.param_groups:
        group["lr"] = cfg.rl_lr * (1 - it / cfg.iterations if cfg.rl_lr_schedule == "linear" else 1.0)
    roll = rollout.cross_model_rollout(wam, world_model, chosen, cfg.group_size, cfg.chunks, generator=g,
                                       num_steps=cfg.unipc_steps, shift=cfg.shift, num_probes=cfg.probes,
                                       lam_traj=cfg.lambdas[0], lam_goal=cfg.lambdas[1], critics=critics,
                                       lam_unc=cfg.lam_unc, share_noise=cfg.wm_noise == "group",
                                       samples=cfg.wm_samples,
                                       part=(part := parallel.share(cfg.groups)))
    t1 = time.time()
    returns = parallel.cat(reward.suffix_returns(roll.rewards, cfg.gamma))  # all groups: --adv-scale batch spans them
    adv = reward.group_advantages(returns, scale=cfg.adv_scale)[part.start: part.stop]
    if cfg.adv_sign == "positive":
        adv = adv.clamp_min(0.0)
    stats = fpo_update(wam, roll, adv.reshape(-1), opt, epochs=cfg.epochs, minibatch=cfg.minibatch,
                       clip_eps=cfg.clip_eps, max_grad_norm=cfg.max_grad_norm, max_log_ratio=cfg.max_log_ratio,
                       generator=g, reuse_trunk=reuse_trunk, target_kl=cfg.target_kl,
                       objective=cfg.objective, max_loss_old=max_loss_old,
                       demo_loss=anchor, lam_demo=cfg.lam_demo)
    t2 = time.time()
    acts, adv = parallel.cat(roll.actions), parallel.cat(adv)
    extra = {"motion": (acts[..., 1:, :6] - acts[..., :-1, :6]).abs().sum(-1).mean().item()}
    extra.update({k: parallel.cat(getattr(roll, k)).float().mean().item() for k in ("sim_success", "disagreement")
                  if getattr(roll, k) is not None})
    extra.update({} if on_rollout is None else on_rollout(roll, chosen[part.start: part.stop]))
    return {"iteration": it + 1, "r_traj": parallel.cat(roll.r_traj).mean().item(),
            "r_goal": parallel.cat(roll.r_goal).mean().item(), "reward": parallel.cat(roll.rewards).mean().item(),
            "adv_mean": adv.mean().item(), "adv_std": adv.std().item(), "adv_abs_max": adv.abs().max().item(),
            "lr": opt.param_groups[0]["lr"], **stats, **extra, "rollout_s": t1 - t0, "update_s": t2 - t1}, roll


def demo_anchor(cfg: Config, wam: WorldActionModel, demos, it: int):
    """``--lam-demo``'s loss as ``fpo_update`` calls it, or None: SFT's action term on a fresh draw of
    this process's share of ``cfg.minibatch`` demonstration chunks, scaled so that the processes' sum
    is the mean over the minibatch. Seeded by (seed, rl_seed, iteration, process), apart from FPO's
    generator, so that ``--lam-demo 0`` repeats the runs made before it existed."""
    if not cfg.lam_demo:
        return None
    if demos is None:
        raise ValueError("--lam-demo > 0 needs the training demonstrations (rl_iteration's demos)")
    g = torch.Generator().manual_seed(int(np.random.default_rng([cfg.seed, it, cfg.rl_seed, parallel.rank()]).integers(2**62)))
    n, times = len(parallel.share(cfg.minibatch)), wam.video_times()
    return lambda: wam.sft_loss(demos.wam_batch(torch.randint(len(demos), (n,), generator=g).numpy(), times),
                                generator=g, video=False) * (n / cfg.minibatch)


def rl_stage(cfg: Config, wam: WorldActionModel, world_model, resets: list, log: Log, resume: bool, on_rollout=None,
             demo_eps=None):
    """Alg. 1 for ``cfg.iterations`` iterations; an atomic checkpoint after each, ``resume``
    continues from it if it was made with the same settings. ``cfg.stop_cfm_growth`` ends RL early
    (the checkpoint keeps the policy before the stopping iteration and says so: a resume does not
    go on). ``on_rollout``: see ``rl_iteration``; ``demo_eps``: the training demonstrations, for
    ``cfg.lam_demo``."""
    if cfg.lam_demo and not demo_eps:
        raise ValueError("--lam-demo > 0 needs the training demonstrations (rl_stage's demo_eps)")
    demos = rollout.Chunks(demo_eps, wam.config, cfg.wm_config()) if cfg.lam_demo else None
    wam.freeze_video()
    critics = tuple(load_model(p, ActionConditionedWorldModel, cfg.device).freeze() for p in cfg.critics)
    opt = torch.optim.AdamW(wam.action_parameters(), lr=cfg.rl_lr, weight_decay=0.0)
    path, first, limit, stopped = os.path.join(cfg.out, "rl.pt"), 0, math.inf, False
    if resume and reusable(cfg, "rl"):
        ckpt = read_checkpoint(path, WorldActionModel)
        first, limit, stopped = ckpt["iteration"], ckpt.get("max_loss_old", math.inf), ckpt.get("stopped", False)
        wam.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        print(f"[rl] {'stopped' if stopped else 'resuming'} after iteration {first}", flush=True)
    record_stage(cfg, "rl")
    start = time.time()
    for it in range(first, first if stopped else cfg.iterations):
        row, _ = rl_iteration(cfg, wam, world_model, resets, opt, it, on_rollout=on_rollout, critics=critics,
                              max_loss_old=limit, demos=demos)
        log("rl", **row)
        if stopped := row.get("stopped", False):
            print(f"[rl] iter {it + 1:3d}/{cfg.iterations}  loss_old {row['loss_old']:.3f} > {limit:.3f} "
                  f"(--stop-cfm-growth {cfg.stop_cfm_growth:g} x iteration 1's): RL ends with iteration {it}'s policy",
                  flush=True)
            save_model(path, wam, optimizer=opt.state_dict(), iteration=it, task=cfg.task, seed=cfg.seed,
                       max_loss_old=limit, stopped=True)
            break
        extra = "".join(f"  {k.replace('_', ' ')} {row[k]:.2f}" for k in ("sim_success", "model_success", "disagreement") if k in row)
        extra += f"  steps {row['fpo_steps']}" if cfg.target_kl else ""
        extra += f"  demo loss {row['demo_loss']:.3f}" if cfg.lam_demo else ""
        print(f"[rl] iter {it + 1:3d}/{cfg.iterations}  reward {row['reward']:9.1f} (traj {row['r_traj']:8.1f}, goal "
              f"{row['r_goal']:8.1f})  ratio [{row['ratio_min']:.3f}, {row['ratio_max']:.3f}]  clip {row['clip_frac']:.3f}"
              f"  kl {row['approx_kl']:.2e}  loss_old {row['loss_old']:.3f}  rollout {row['rollout_s']:.1f}s "
              f"update {row['update_s']:.1f}s{extra}  {_eta(start, it + 1 - first, cfg.iterations - first)}", flush=True)
        if it == 0 and cfg.stop_cfm_growth:
            limit = cfg.stop_cfm_growth * row["loss_old"]
        save_model(path, wam, optimizer=opt.state_dict(), iteration=it + 1, task=cfg.task, seed=cfg.seed,
                   max_loss_old=limit)
    return wam


# ------------------------------------------------------------------------------------ evaluation in UR5Sim


def wilson(k: int, n: int, z: float = 1.96):
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


@torch.no_grad()
def evaluate(wam: WorldActionModel, task: str, episodes: int, first_seed: int, *, seed: int = 0,
             unipc_steps: int = UNIPC_STEPS, shift: float = FLOW_SHIFT, pool: int = 16) -> dict:
    """Closed-loop success of a WAM in UR5Sim on seeds first_seed .. first_seed + episodes - 1.

    Each chunk is sampled for all running episodes at once and executed row by row; an episode
    ends at the first control step where ``success()`` holds, or at the task's time limit; its
    ``end_states`` entry is what ``success()`` tested then (``UR5Sim.success_parts``). Time is
    simulated seconds (control steps / control_hz). Several processes (parallel.py) each run a
    block of the seeds with their own sampling noise (rank 0's is one process's)."""
    wam.eval()
    g, cfg, mine = torch.Generator().manual_seed(seed + 1_000_003 * parallel.rank()), wam.config, parallel.share(episodes)
    envs = [ur5.UR5Sim(task, image_size=cfg.image_size, cameras=cfg.cameras, control_hz=cfg.control_hz)
            for _ in range(max(1, min(pool, len(mine))))]
    results, start = [], time.time()
    for w0 in range(0, len(mine), len(envs)):
        seeds = [first_seed + i for i in mine[w0: w0 + len(envs)]]
        obs = [envs[i].reset(s) for i, s in enumerate(seeds)]
        steps, done = [0] * len(seeds), [False] * len(seeds)
        for _ in range(envs[0].max_chunks):
            run = [i for i in range(len(seeds)) if not done[i]]
            if not run:
                break
            _, _, actions = wam.sample(np.stack([obs[i].images for i in run]), [envs[i].instruction for i in run],
                                       generator=g, num_steps=unipc_steps, shift=shift)
            for j, i in enumerate(run):
                for row in actions[j].cpu().double().numpy():
                    obs[i] = envs[i].step(row[None])
                    steps[i] += 1
                    if envs[i].success():
                        done[i] = True
                        break
        results += [(done[i], steps[i], steps[i] / envs[i].control_hz, seeds[i], envs[i].success_parts())
                    for i in range(len(seeds))]
        print(f"  eval episodes {len(results)}/{len(mine)}  {_eta(start, len(results), len(mine))}", flush=True)
    results = parallel.gather(results)
    ok = [r for r in results if r[0]]
    s = len(ok)
    out = {"success_rate": s / episodes, "successes": s, "episodes": episodes, "ci95": wilson(s, episodes),
           "first_seed": first_seed, "sampling_seed": seed, "successful_seeds": [r[3] for r in ok],
           "outcomes": [r[0] for r in results], "control_steps": [r[1] if r[0] else None for r in results],
           "end_states": [r[4] for r in results]}
    for name, col in (("time_s", 2), ("control_steps", 1)):
        vals = [r[col] for r in ok]
        out[f"mean_{name}"] = float(np.mean(vals)) if vals else None
        out[f"median_{name}"] = float(np.median(vals)) if vals else None
    return out


def table(results: dict) -> str:
    """The Tables I/II row format: success (95% CI), mean/median time and control steps."""
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    lines = [f"{'policy':8s} {'success':>8s} {'95% CI':>13s} {'n':>4s} {'time mean/median (s)':>22s} "
             f"{'steps mean/median':>18s}"]
    for name, r in results.items():
        ci = f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
        lines.append(f"{name:8s} {r['success_rate']:8.1%} {ci:>13s} {r['successes']:4d} "
                     f"{fmt(r['mean_time_s'], '.1f') + ' / ' + fmt(r['median_time_s'], '.1f'):>22s} "
                     f"{fmt(r['mean_control_steps'], '.1f') + ' / ' + fmt(r['median_control_steps'], '.0f'):>18s}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ the pipeline

# Each stage: its file, the fields its result depends on, and the stages it is built from. A stage
# file is reused (--resume, --init-from) only if it was made with the same values of all of these.
STAGES = {
    "demos": ("demos.npz", ("task", "image_size", "cameras", "demos"), ()),
    "play": ("play.npz", ("task", "image_size", "cameras", "play_episodes"), ()),
    "sft": ("sft.pt", ("seed", "latent_size", "wam_width", "wam_depth", "head_width", "head_depth", "sft_steps",
                       "sft_batch", "sft_lr", "val_every"), ("demos",)),
    "policy": ("policy.npz", ("policy_episodes", "unipc_steps", "shift"), ("sft",)),
    "world_model": ("world_model.pt", ("wm_seed", "latent_size", "wm_generative", "wm_change_std", "wm_arch",
                                       "wm_patch", "wm_width", "wm_depth", "wm_history", "wm_coords",
                                       "wm_change_weight", "wm_steps", "wm_batch", "wm_lr", "wm_ema", "wm_unroll",
                                       "val_every"),
                    ("demos", "play", "policy")),
    "rl": ("rl.pt", ("world_model", "rl_seed", "resets", "goal_image", "groups", "group_size", "chunks", "gamma",
                     "adv_scale", "adv_sign", "objective", "probes", "clip_eps", "epochs", "minibatch", "rl_lr",
                     "rl_lr_schedule", "iterations", "max_grad_norm", "max_log_ratio", "target_kl", "stop_cfm_growth",
                     "lam_demo", "reward", "lam_traj", "lam_goal", "unipc_steps", "shift", "critic", "lam_unc",
                     "wm_sample_steps", "wm_noise", "wm_samples"),
           ("sft", "world_model")),
}
MANIFEST = "stages.json"  # stage -> the settings that made its file
RUN_FILES = ("config.json", MANIFEST, "metrics.jsonl", "summary.json") + tuple(f for f, _, _ in STAGES.values())


def stage_key(cfg: Config, stage: str) -> dict:
    """The values of every field that ``stage``'s result depends on, its upstream stages' included."""
    _, own, upstream = STAGES[stage]
    moot = {"lam_unc": not cfg.critic, "iterations": cfg.rl_lr_schedule == "constant"}  # a longer run extends a constant one
    key = {name: getattr(cfg, name) for name in own if not moot.get(name)}
    # no policy data: no SFT model upstream of W; the simulator as world model: no learned W upstream of RL
    moot_up = {"policy": not cfg.policy_episodes, "world_model": cfg.world_model == "sim"}
    for up in (u for u in upstream if not moot_up.get(u)):
        key.update(stage_key(cfg, up))
    return dict(sorted(key.items()))


def _manifest(out: str) -> dict:
    """stage -> the settings recorded for it; a field recorded before it existed reads as its value then."""
    path = os.path.join(out, MANIFEST)
    made = json.load(open(path)) if os.path.exists(path) else {}
    for key in made.values():  # a world model recorded by its sampling steps, before those became RL's
        if "wm_sample_steps" in key:
            key.setdefault("wm_generative", key["wm_sample_steps"] > 0)
    return {stage: {**stage_key(Config(**recorded({})), stage), **key} for stage, key in made.items()}


def _differs(made: dict, want: dict) -> list:
    """The fields whose recorded value is not the one this run asks for (a field no longer used is moot)."""
    return [k for k in want if made.get(k) != want[k]]


def reusable(cfg: Config, stage: str) -> bool:
    """Whether ``stage``'s file in cfg.out can be reused: it exists and was made with the settings
    this run asks for. A file made with other settings is an error naming them (it would mix runs)."""
    path = os.path.join(cfg.out, STAGES[stage][0])
    if not os.path.exists(path):
        return False
    made, want = _manifest(cfg.out).get(stage), stage_key(cfg, stage)
    if made is None:
        raise RunError(f"{path} has no record in {MANIFEST} of the settings that made it; remove it, or rerun "
                       "with --overwrite")
    diff = _differs(made, want)
    if diff:
        flag = lambda k: "--wm-sample-steps > 0:" if k == "wm_generative" else f"--{k.replace('_', '-')}"  # noqa: E731
        raise RunError(f"{path} was made with " + ", ".join(f"{flag(k)} {made.get(k)!r}" for k in diff)
                       + "; this run asks for " + ", ".join(f"{want[k]!r}" for k in diff)
                       + ". Use another --out (with --init-from to share what matches) or --overwrite.")
    done = read_checkpoint(path, WorldActionModel)["iteration"] if stage == "rl" else 0
    if done > cfg.iterations:
        raise RunError(f"{path} holds {done} RL iterations, more than --iterations {cfg.iterations}")
    return True


def record_stage(cfg: Config, stage: str) -> None:
    write_json(os.path.join(cfg.out, MANIFEST), {**_manifest(cfg.out), stage: stage_key(cfg, stage)})


def _beside(stage: str, files) -> list:
    """The files kept beside a stage's own: SFT's snapshots, an averaged world model's trained weights (``fit``)."""
    prefix = {"sft": "sft_step", "world_model": "world_model_trained"}.get(stage)
    return [f for f in files if prefix and f.startswith(prefix) and f.endswith(".pt")]


def prepare(cfg: Config, resume: bool, overwrite: bool, init_from: str | None) -> None:
    """The run directory: a fresh run refuses one holding a run unless ``overwrite``; ``init_from`` (one run
    directory, or several comma-separated) links in, for each stage, the file of the first directory whose
    record matches this run's settings (rl.pt, with its iterations' records, if <= --iterations, else RL
    replays)."""
    existing = sorted(f for f in (os.listdir(cfg.out) if os.path.isdir(cfg.out) else ())
                      if f in RUN_FILES or any(_beside(stage, [f]) for stage in STAGES))
    parallel.barrier()  # every process has looked before rank 0 changes anything
    if existing and not resume:
        if not overwrite:
            raise RunError(f"{cfg.out} already holds a run ({', '.join(existing[:4])}...): --resume continues it, "
                           "--overwrite replaces it, or choose another --out")
        for f in existing if parallel.is_main() else ():
            os.remove(os.path.join(cfg.out, f))
    os.makedirs(cfg.out, exist_ok=True)
    made = {d: _manifest(d) for d in _paths(init_from)} if parallel.is_main() else {}
    for stage, (name, _, _) in STAGES.items():
        if os.path.exists(os.path.join(cfg.out, name)):
            continue
        for d, record in made.items():
            src = os.path.join(d, name)
            if stage not in record or _differs(record[stage], stage_key(cfg, stage)) or not os.path.exists(src):
                continue
            ckpt = read_checkpoint(src, WorldActionModel) if stage == "rl" else {}
            if ckpt.get("iteration", 0) <= cfg.iterations:
                for f in [name] + _beside(stage, os.listdir(d)):
                    _link(os.path.join(d, f), os.path.join(cfg.out, f))
                if stage == "rl":
                    _carry_rl_rows(d, cfg.out, ckpt["iteration"] + ckpt.get("stopped", False))
                record_stage(cfg, stage)
                print(f"   {name} from {d}", flush=True)
                break
    parallel.barrier()


def _carry_rl_rows(src: str, out: str, last: int) -> None:
    """The RL records of a linked rl.pt's iterations (up to ``last``, a stopped run's row included) into
    ``out``'s metrics.jsonl, so that a run which continues the checkpoint logs its whole curve."""
    path, log = os.path.join(src, "metrics.jsonl"), Log(out)
    for row in read_metrics(path, "rl") if os.path.exists(path) else ():
        if row["iteration"] <= last:
            log(**row)


def check_init_from(p: argparse.ArgumentParser, text: str | None) -> None:
    """--init-from's usage error, before anything is written: each directory must hold a run."""
    for d in _paths(text):
        if not os.path.isfile(os.path.join(d, MANIFEST)):
            p.error(f"--init-from {d!r}: not a run directory (no {MANIFEST})")


def _link(src: str, dst: str) -> None:
    try:
        os.link(src, dst)  # every writer replaces files atomically, so the source is never changed
    except OSError:
        shutil.copy2(src, dst)


def rl_resets(cfg: Config, train_eps: list, wm, control_hz: float) -> list:
    """D_reset as RL draws from it: the training demonstrations' first frames, or ``cfg.resets``
    fresh simulator states; with ``--goal-image model`` each goal is W's own prediction of the
    expert's actions from that reset."""
    reset_eps = train_eps if not cfg.resets else rollout.expert_episodes(cfg.task, cfg.resets, RESET_SEED, cfg.image_size,
                                                                         cfg.views)
    resets = rollout.resets_from(reset_eps)
    if cfg.goal_image == "model":
        goals = rollout.model_goals(wm, reset_eps, control_hz, torch.Generator().manual_seed(cfg.wm_seed))
        resets = [replace(r, goal=g) for r, g in zip(resets, goals)]
    return resets


def run(cfg: Config, resume: bool = False, overwrite: bool = False, init_from: str | None = None) -> dict:
    """Demonstrations, play data, SFT, world model, RL, and the SFT-vs-RL evaluation."""
    cfg = cfg.resolved()
    parallel.init(torch.device(cfg.device))
    for name in ("groups", "sft_batch", "wm_batch"):  # a group never spans processes; batches split evenly
        if getattr(cfg, name) % parallel.world():
            _bad(name, getattr(cfg, name), f"a multiple of the number of processes ({parallel.world()})")
    prepare(cfg, resume, overwrite, init_from)
    resume = resume or bool(init_from)
    if resume:
        for key in STAGES:  # every file of other settings is refused before anything is written
            reusable(cfg, key)
    log, wall, t_all = Log(cfg.out), {}, time.time()
    write_json(os.path.join(cfg.out, "config.json"), asdict(cfg))

    def stage(name, key, make, load=None):
        """When resuming, ``load`` the finished file of stage ``key`` (after checking the settings
        that made it), else record the settings and ``make`` it (``make`` continues a partial RL)."""
        t = time.time()
        print(f"== {name}", flush=True)
        done = bool(key) and resume and reusable(cfg, key) and load is not None
        if key and not done:
            record_stage(cfg, key)
        result = load() if done else make()
        parallel.barrier()  # what rank 0 wrote is there for all
        wall[name] = time.time() - t
        log("wall", name=name, seconds=wall[name])
        return result

    def episodes(name, key, kind, count, first_seed):
        path = os.path.join(cfg.out, STAGES[key][0])

        def make():  # each process its block of the seeds (a policy numbers its episodes from the first seed)
            mine = parallel.share(count)
            policy = kind if isinstance(kind, str) else lambda env, rng, i: kind(env, rng, mine.start + i)
            eps = parallel.gather(ur5.collect(cfg.task, len(mine), first_seed + mine.start, policy, cfg.image_size,
                                              cfg.views))
            if parallel.is_main():
                ur5.save_episodes(path, eps)
            return eps

        def load():
            try:
                return ur5.load_episodes(path)
            except ValueError as err:
                raise RunError(f"{err}. Delete {path} and rerun with --resume to record it again.") from None

        return stage(name, key, make, load)

    demos = episodes("demonstrations", "demos", "expert", cfg.demos, DEMO_SEED)
    play = [] if cfg.world_model == "sim" else episodes("play data", "play", "play", cfg.play_episodes, PLAY_SEED)
    (train_eps, test_eps), (play_train, play_val) = split(demos), split(play)
    print(f"   {len(train_eps)} train / {len(test_eps)} test demonstrations, {len(play)} play episodes "
          f"(expert success {np.mean([e['success'] for e in demos]):.2f})", flush=True)
    sft_path, wm_path = os.path.join(cfg.out, "sft.pt"), os.path.join(cfg.out, "world_model.pt")
    wam = stage("sft", "sft", lambda: train_wam(cfg, train_eps, test_eps, log),
                lambda: load_model(sft_path, WorldActionModel, cfg.device))
    policy = [] if not cfg.policy_episodes or cfg.world_model == "sim" else episodes(
        "policy data", "policy", rollout.wam_policy(wam, cfg.seed, cfg.unipc_steps, cfg.shift), cfg.policy_episodes,
        POLICY_SEED)
    policy_train, policy_val = split(policy)
    if cfg.world_model == "sim":
        wm = rollout.SimulatorWorldModel(cfg.task, cfg.latent_size, cfg.views, cfg.image_size, wam.config.chunk,
                                         wam.config.control_hz)
    else:
        wm = stage("world model", "world_model", lambda: train_world_model(cfg, train_eps + play_train + policy_train,
                                                                           play_val + policy_val, log),
                   lambda: load_world_model(cfg, wm_path))
    resets = rl_resets(cfg, train_eps, wm, wam.config.control_hz)
    rl_wam = stage("rl", "rl", lambda: rl_stage(cfg, load_model(sft_path, WorldActionModel, cfg.device), wm, resets,
                                               log, resume, demo_eps=train_eps))
    results = {}
    for name, model in (("sft", wam), ("rl", rl_wam)):
        results[name] = stage(f"eval {name}", None, lambda model=model: evaluate(
            model, cfg.task, cfg.eval_episodes, cfg.eval_first_seed, seed=cfg.seed, unipc_steps=cfg.unipc_steps,
            shift=cfg.shift))
        log("eval", checkpoint=name, **results[name])
    wall["total"] = time.time() - t_all
    summary = {"task": cfg.task, "eval": results, "wall_s": wall}
    write_json(os.path.join(cfg.out, "summary.json"), summary)
    print(table(results))
    print(f"wall time {wall['total']:.1f}s  ({', '.join(f'{k} {v:.1f}s' for k, v in wall.items() if k != 'total')})")
    return summary


# ------------------------------------------------------------------------------------ the CLI


def _add_flag(p, name: str, eval_flag: bool = False) -> None:
    f = next(f for f in fields(Config) if f.name == name)
    domain, tiny = f.metadata["domain"][1], f"; --tiny: {TINY[name]!r}" if name in TINY and not eval_flag else ""
    default = "the checkpoint's" if eval_flag and name in ("task", "seed") else repr(f.default)
    p.add_argument(f"--{name.replace('_', '-')}", type=type(f.default), default=None,
                   help=f"{f.metadata['help']} ({domain + '; ' if domain else ''}default {default}{tiny})")


def config_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with one flag per Config field (used by train.py and by experiments.py)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    for f in fields(Config):
        _add_flag(p, f.name)
    return p


def config_from(args, tiny: bool = False, base: Config | None = None) -> Config:
    given = {f.name: getattr(args, f.name) for f in fields(Config) if getattr(args, f.name, None) is not None}
    base = base or (Config(**{**TINY, "out": os.path.join("runs", "tiny")}) if tiny else Config())
    return replace(base, **given)


def eval_main(argv) -> dict:
    p = argparse.ArgumentParser(prog="train.py eval", description="Closed-loop evaluation of a WAM checkpoint "
                                "(SFT or RL) in UR5Sim on held-out seeds; the last line printed is one JSON object. "
                                "Task and sampling seed default to the checkpoint's, as in the run's own evaluation.")
    p.add_argument("--checkpoint", required=True, help="sft.pt or rl.pt of a run")
    for name in ("eval_episodes", "eval_first_seed", "task", "seed", "unipc_steps", "shift", "device"):
        _add_flag(p, name, eval_flag=True)
    a = p.parse_args(argv)
    try:
        ckpt = read_checkpoint(a.checkpoint, WorldActionModel)
        cfg = config_from(a, base=Config(task=ckpt.get("task", "laptop"), seed=ckpt.get("seed", 0))).resolved()
        wam = load_model(a.checkpoint, WorldActionModel, cfg.device)
    except (RunError, FileNotFoundError) as err:
        p.error(str(err))
    res = evaluate(wam, cfg.task, cfg.eval_episodes, cfg.eval_first_seed, seed=cfg.seed, unipc_steps=cfg.unipc_steps,
                   shift=cfg.shift)
    print(table({os.path.basename(a.checkpoint): res}))
    print(json.dumps(res))
    return res


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["eval"]:
        return eval_main(argv[1:])
    p = config_parser("train.py", "The full pipeline (demonstrations, SFT, world model, RL, evaluation). "
                      "'train.py eval --help': evaluate a checkpoint. The experiments: 'python experiments.py --help'.")
    p.add_argument("--tiny", action="store_true", help="the smoke run: tiny data and models (about 30-60 s on a 2-core CPU)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out: reuse every finished stage made "
                   "with the same settings (a stage made with others is an error naming them), continue RL from rl.pt")
    p.add_argument("--overwrite", action="store_true", help="replace the run that --out holds (default: refuse)")
    p.add_argument("--init-from", default=None, metavar="DIR[,DIR...]", help="start from other runs' finished "
                   "stages whose settings match this run's (linked into --out; each stage from the first directory "
                   "that has it), e.g. a new --rl-lr on the same SFT model")
    a = p.parse_args(argv)
    check_init_from(p, a.init_from)
    try:
        return run(config_from(a, a.tiny), resume=a.resume, overwrite=a.overwrite, init_from=a.init_from)
    except RunError as err:
        p.error(str(err))
    finally:
        parallel.close()


if __name__ == "__main__":
    main()
