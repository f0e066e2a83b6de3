"""The Results section: the success classifier, Q1-Q4, world-model fidelity, gap pictures, the benchmark.

Paper section: Experiments (Q1 `sec:gap`, Q2 Tables `tab:main_results` / `tab:execution_efficiency`,
Q3 Fig. `fig:reward_ablation`, Q4 Figs. `fig:reward` / `fig:reward-point`). Each command reads a
finished run directory of ``python train.py`` and writes its numbers as JSON and its figures as PNG
next to them; nothing in the method imports this file.

    python experiments.py q1 --run runs/laptop
    python experiments.py q2 --seeds 0 1 2
    python experiments.py q3 --run runs/laptop
    python experiments.py q4 --run runs/laptop
    python experiments.py fidelity --runs runs/laptop
    python experiments.py curve --run runs/laptop
    python experiments.py gap --run runs/laptop
    python experiments.py bench --run runs/laptop
    python experiments.py processes
    python experiments.py paired --a results/A.json --b results/B.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict, replace

import numpy as np
import torch
import torch.nn.functional as F

import reward
import rollout
import train
import unipc
import ur5
from wam import VOCAB, WorldActionModel, to_latent_frames, tokenize, video_frames
from world_model import ActionConditionedWorldModel


def load_run(run: str):
    """(Config, frozen world model, training demonstrations) of a finished run directory."""
    cfg = train.Config(**run_settings(run))
    wm = train.load_world_model(cfg, os.path.join(run, "world_model.pt"))
    return cfg, wm, train.split(ur5.load_episodes(os.path.join(run, "demos.npz")))[0]


def run_settings(run: str) -> dict:
    """A run's config.json as a dict; a field it lacks came later, at the value it had then (train.recorded)."""
    return train.recorded(json.load(open(os.path.join(run, "config.json"))))


def save_json(path: str, obj) -> None:
    """``obj`` as JSON at a caller-given ``path``, its directory made if missing (``--out results/x.json``)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    train.write_json(path, obj)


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
        return torch.sigmoid(self(torch.as_tensor(frames).float().cpu(), instructions))


def _labelled_frames(episodes: list, size: int):
    frames = torch.cat([video_frames(ep["images"], size) for ep in episodes])
    labels = torch.as_tensor(np.concatenate([ep["successes"] for ep in episodes]), dtype=torch.float32)
    texts = [str(ep["instruction"]) for ep in episodes for _ in range(len(ep["images"]))]
    return frames, labels, texts


def train_classifier(train_eps: list, val_eps: list, size: int, steps: int, seed: int, path: str):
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
            print(f"[classifier] step {step:5d}/{steps}  loss {loss.item():.4f}  {train._eta(start, step, steps)}",
                  flush=True)
    model.eval()
    vf, vl, vt = _labelled_frames(val_eps, size)
    with torch.no_grad():
        pred = torch.cat([model.prob(vf[s:s + 256], vt[s:s + 256]) for s in range(0, len(vf), 256)]) > 0.5
    acc = {"accuracy": (pred == (vl > 0.5)).float().mean().item(),
           "accuracy_success": (pred[vl > 0.5]).float().mean().item() if (vl > 0.5).any() else None,
           "accuracy_failure": (~pred[vl < 0.5]).float().mean().item(), "frames": len(vl)}
    ur5.atomic_write(path, lambda f: torch.save({"kind": "SuccessClassifier", "size": size, "views": frames.shape[1],
                                                 "state_dict": model.state_dict(), **acc}, f))
    return model, acc


def classifier(run: str, steps: int = 1500) -> tuple:
    """(classifier, its held-out accuracy) of a run: ``classifier.pt`` there, trained on first use
    from the run's training demonstrations and play data (held-out ones for the accuracy)."""
    path = os.path.join(run, "classifier.pt")
    if not os.path.exists(path):
        cfg = train.Config(**run_settings(run))
        demos = train.split(ur5.load_episodes(os.path.join(run, "demos.npz")))
        play = train.split(ur5.load_episodes(os.path.join(run, "play.npz")))
        train_classifier(demos[0] + play[0], demos[1] + play[1], cfg.latent_size, steps, cfg.wm_seed, path)
    ckpt = train.read_checkpoint(path, SuccessClassifier)
    model = SuccessClassifier(ckpt["size"], ckpt["views"])
    model.load_state_dict(ckpt["state_dict"])
    return model.eval().requires_grad_(False), {k: ckpt[k] for k in ("accuracy", "accuracy_success",
                                                                       "accuracy_failure", "frames")}


def model_success(clf: SuccessClassifier, roll: rollout.Rollout, resets: list) -> torch.Tensor:
    """The classifier's success probability ``[B, G]`` for the final predicted frame of each rollout."""
    B, G = roll.r_goal.shape
    final = roll.video_w[:, :, -1, -1].flatten(0, 1).float()
    return clf.prob(final, [r.instruction for r in resets for _ in range(G)]).reshape(B, G)


# ------------------------------------------------------------------------------------ the truth, which the paper lacked


def chunk_progress(label: str, total: int):
    """``rollout.cross_model_rollout``'s ``on_chunk`` for a long batched rollout: a line per chunk."""
    start = time.time()
    return lambda n: print(f"   {label}: chunk {n}/{total} in the world model, {train._eta(start, n, total)}", flush=True)


def sim_outcomes(task: str, resets: list, actions: torch.Tensor, image_size: int = 64) -> np.ndarray:
    """Execute each rollout's action chunks ``[B, G, N, H_a, 7]`` open loop in UR5Sim from its
    reset's seed; success ``[B, G]`` if ``success()`` holds at any control step."""
    return sim_endings(task, resets, actions, image_size)[0]


def sim_endings(task: str, resets: list, actions: torch.Tensor, image_size: int = 64):
    """``sim_outcomes`` and each rollout's ``success_parts()`` where it ended (its first success or
    its last action), rollout by rollout (B * G dicts)."""
    env = ur5.UR5Sim(task, image_size=image_size, cameras=("front",))
    B, G = actions.shape[:2]
    out, parts = np.zeros((B, G), bool), []
    for b in range(B):
        for i in range(G):
            env.reset(resets[b].seed)
            for row in actions[b, i].reshape(-1, 7).cpu().double().numpy():
                env.step(row[None])
                if env.success():
                    out[b, i] = True
                    break
            parts.append(env.success_parts())
    return out, parts


def auroc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (ties count one half); NaN
    when one class is absent."""
    s, y = np.asarray(scores, float).ravel(), np.asarray(labels, bool).ravel()
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    return float(greater / (len(pos) * len(neg)))


def bootstrap_ci(statistic, score: np.ndarray, truth: np.ndarray, resamples: int = 2000, seed: int = 0) -> list:
    """95% percentile interval of ``statistic(score, truth)`` (arrays ``[B, G]``) when the B reset
    states are resampled with replacement: rollouts from one state are not independent trials, so
    the state, not the rollout, is the unit. Resamples where the statistic is undefined (one
    outcome only) are dropped."""
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(truth), (resamples, len(truth)))
    vals = np.array([statistic(score[r], truth[r]) for r in rows], float)
    vals = vals[~np.isnan(vals)]
    return [float(np.quantile(vals, 0.025)), float(np.quantile(vals, 0.975))] if len(vals) else [float("nan")] * 2


def held_out_resets(task: str, count: int, first_seed: int, image_size: int, cameras, goals: bool = True) -> list:
    """Reset states of UR5Sim seeds first_seed.. (never used for training); with ``goals`` the goal
    image is the final frame of the expert from that state (privileged, simulator only)."""
    if goals:
        return rollout.resets_from(rollout.expert_episodes(task, count, first_seed, image_size, cameras))
    env, out = ur5.UR5Sim(task, image_size=image_size, cameras=cameras), []
    for s in range(first_seed, first_seed + count):
        obs = env.reset(s)
        out.append(rollout.Reset(obs.images, env.instruction, obs.images, np.append(obs.tcp, obs.gripper), s))
    return out


# ------------------------------------------------------------------------------------ world-model fidelity


def psnr_table(model: ActionConditionedWorldModel, data: train.Chunks, batch: int = 64, changed: float = 8.0,
               calls: int = 1) -> dict:
    """PSNR of the world model's predicted frames on held-out clips, against copying the last frame:
    over all pixels, and over the pixels the clip changes (any channel by more than ``changed``
    levels from the last observed frame), where the static background cannot hide the difference.
    With ``calls`` > 1 the model goes on to predict the clip's next (calls - 1) x T_w frames, each
    call from its own prediction before (as in a rollout), and ``later_calls`` scores each later
    call likewise, against the frame observed before the first call."""
    se = np.zeros((calls, 4))  # per call: model, copy, model where changed, copy where changed
    n, n_changed = np.zeros(calls), np.zeros(calls)
    g = torch.Generator().manual_seed(0)  # a generative world model's sampling noise
    start, every = time.time(), max(1, math.ceil(len(data) / batch / 10))  # about ten progress lines
    with torch.no_grad():
        for s in range(0, len(data), batch):
            idx, images = np.arange(s, min(s + batch, len(data))), None
            for k in range(calls):
                b = data.wm_batch(idx, model.config, k * model.config.frames)
                images = b["images"] if images is None else images
                copy = b["images"][:, -1:] if k == 0 else copy
                pred = model.predict(images, b["poses_history"], b["poses_future"], g).cpu()
                images = model.next_frames(images, pred).cpu()
                moving = ((b["target"] - copy).abs() > changed).any(-3, keepdim=True).expand_as(b["target"])
                for j, guess in enumerate((pred, copy)):
                    err = (guess - b["target"]).pow(2)
                    se[k, j] += err.sum().item()
                    se[k, 2 + j] += err[moving].sum().item()
                n[k] += b["target"].numel()
                n_changed[k] += int(moving.sum())
            done = idx[-1] + 1
            if (s // batch + 1) % every == 0 or done == len(data):
                print(f"   PSNR: {done}/{len(data)} clips x {calls} calls, {train._eta(start, done, len(data))}",
                      flush=True)

    def to_psnr(e, count):
        return None if count == 0 else math.inf if e == 0 else 10 * math.log10(255.0**2 * count / e)

    out = [{"psnr_model": to_psnr(se[k, 0], n[k]), "psnr_copy_last": to_psnr(se[k, 1], n[k]),
            "psnr_model_changed": to_psnr(se[k, 2], n_changed[k]),
            "psnr_copy_last_changed": to_psnr(se[k, 3], n_changed[k]), "changed_fraction": float(n_changed[k] / n[k])}
           for k in range(calls)]
    return {**out[0], "clips": len(data), **({"later_calls": out[1:]} if calls > 1 else {})}


def world_model_train_s(run: str) -> float | None:
    """Seconds it took to train ``run``'s world model: the checkpoint's own record, which a run that
    linked the model (--init-from) shares. A checkpoint written before it kept the record is timed
    by its run's world-model stage if that stage trained it (it logged training steps), and is
    None (not known here) if the run linked it, whose stage took only the link's time."""
    trained = train.read_checkpoint(os.path.join(run, "world_model.pt"), ActionConditionedWorldModel).get("train_s")
    if trained is None:
        rows = train.read_metrics(os.path.join(run, "metrics.jsonl"))
        if any(r.get("stage") == "world_model" for r in rows):
            trained = sum(r["seconds"] for r in rows if r.get("stage") == "wall" and r["name"] == "world model")
    return trained


def fidelity(run: str, *, groups: int = 16, group_size: int = 16, sample_steps: int | None = None,
             rl_policy: str | None = None, clips_from: str | None = None, critic: str | None = None,
             wm_noise: str | None = None, wm_samples: int | None = None) -> dict:
    """How far a run's world model tracks the simulator (``fidelity.json``): PSNR on the clips of
    the held-out play episodes against copying the last frame (and over the run's N chunks, each
    call from the model's own prediction before, ``psnr_table``'s ``later_calls``), and on
    rollouts of the run's SFT policy and of an RL policy (``rl_policy``, default the run's
    ``rl.pt``) from held-out states the success classifier on the predicted final frames and each reward term against the truth
    (the simulator executing the same actions), each AUROC with a 95% interval over reset states
    (``bootstrap_ci``) and the per-rollout data behind it, plus the wall time it took to train.
    ``sample_steps`` overrides a generative model's UniPC steps. ``clips_from`` (a run of the same
    task, image size and cameras) adds the PSNR on that run's held-out play clips as well, so that
    models trained on different play data can be compared on the same clips. ``critic`` (a run
    whose world model has W's frames and history, e.g. another ``--wm-seed``) adds, per rollout
    and chunk, its ``reward.disagreement`` with W (as ``--critic`` gives RL), whether that flags the
    rollouts where the classifier on W's prediction is wrong, and how the RL reward ranks the
    truth with and without ``lam_unc`` x disagreement. ``wm_noise`` overrides the run's ``--wm-noise``
    (group: a generative model's noise shared within each group, as RL would draw it) and
    ``wm_samples`` its ``--wm-samples`` (the reward terms averaged over that many consequences of each
    chunk; the classifier still judges the first, the rollout's own final frames)."""
    cfg, wm, _ = load_run(run)
    cfg = replace(cfg, wm_noise=wm_noise or cfg.wm_noise, wm_samples=wm_samples or cfg.wm_samples)
    critics = (load_run(critic)[1],) if critic else ()
    if critics and not wm.config.accepts_critic(critics[0].config):  # refused now, not after the PSNR tables
        raise ValueError(f"{critic}: its world model cannot be {run}'s critic (a regression model with the same "
                         "frames, cameras and history is needed)")
    if (cfg.wm_noise == "group" or cfg.wm_samples > 1) and not wm.config.generative:
        raise ValueError(f"{run}: its world model draws no noise to share or to sample again (--wm-noise group and "
                         "--wm-samples > 1 need a generative one)")
    if sample_steps:
        wm.config.sample_steps = sample_steps
    def held_out_psnr(source):  # the clips of the held-out play episodes of run ``source``
        play_val = train.split(ur5.load_episodes(os.path.join(source, "play.npz")))[1]
        return psnr_table(wm, rollout.Chunks(play_val, cfg.wam_config(), wm.config), calls=cfg.chunks)

    res = held_out_psnr(run)
    db = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731  (None: no pixel changed)
    print(f"world model PSNR on {res['clips']} held-out play clips {db(res['psnr_model'])} dB vs copy-last-frame "
          f"{db(res['psnr_copy_last'])} dB; on the {res['changed_fraction']:.1%} of pixels that change "
          f"{db(res['psnr_model_changed'])} vs {db(res['psnr_copy_last_changed'])} dB; calls 2..{cfg.chunks} from "
          "its own predictions, where pixels change: " + ", ".join(f"{db(c['psnr_model_changed'])} vs "
                                                                   f"{db(c['psnr_copy_last_changed'])}"
                                                                   for c in res.get("later_calls", [])), flush=True)
    if clips_from:
        c = res["common_clips"] = {"run": clips_from, **held_out_psnr(clips_from)}
        print(f"world model PSNR on the {c['clips']} held-out play clips of {clips_from}: on the changing pixels "
              f"{c['psnr_model_changed']:.2f} vs copy-last-frame {c['psnr_copy_last_changed']:.2f} dB", flush=True)
    clf, _ = classifier(run)
    ci = lambda v: f"[{v[0]:.2f}, {v[1]:.2f}]"  # noqa: E731
    resets = held_out_resets(cfg.task, groups, cfg.eval_first_seed + 900_000, cfg.image_size, cfg.views)
    for policy, path in (("sft", os.path.join(run, "sft.pt")), ("rl", rl_policy or os.path.join(run, "rl.pt"))):
        wam = train.load_model(path, WorldActionModel, cfg.device).eval()
        print(f"   {policy}: {groups} states x {group_size} rollouts of {path} in the world model, then in the simulator "
              "for the truth ...", flush=True)
        roll = rollout.cross_model_rollout(wam, wm, resets, group_size, cfg.chunks, generator=torch.Generator().manual_seed(3),
                                           num_steps=cfg.unipc_steps, shift=cfg.shift, critics=critics,
                                           share_noise=cfg.wm_noise == "group", samples=cfg.wm_samples,
                                           on_chunk=chunk_progress(policy, cfg.chunks))
        print(f"   {policy}: executing the {groups * group_size} rollouts' actions in the simulator ...", flush=True)
        truth, ends = sim_endings(cfg.task, resets, roll.actions, cfg.image_size)
        prob = model_success(clf, roll, resets).numpy()
        terms = rank_terms(roll, truth, cfg)
        combined = np.array(terms["combined"]["return"])
        r = res[policy] = {"policy": path, "auroc_classifier_vs_truth": auroc(prob, truth),
                           "auroc_classifier_ci95": bootstrap_ci(auroc, prob, truth),
                           "classifier_success": float((prob > 0.5).mean()), "true_success": float(truth.mean()),
                           "classifier_prob": prob.tolist(), "truth": truth.tolist(), "truth_ends": ends, "reward": terms,
                           "auroc_reward_ci95": bootstrap_ci(lambda s, y: _within_groups(s, y)[0], combined, truth)}
        print(f"   {policy}: classifier on predicted final frames vs truth AUROC {r['auroc_classifier_vs_truth']:.3f} "
              f"{ci(r['auroc_classifier_ci95'])} (classifier success {r['classifier_success']:.2f}, true "
              f"{r['true_success']:.2f}, {int(truth.sum())} successes); combined reward vs truth AUROC within groups "
              f"{terms['combined']['auroc_within_groups']:.3f} {ci(r['auroc_reward_ci95'])} "
              f"({terms['combined']['groups_with_both']} groups with both outcomes)", flush=True)
        if cfg.task == "laptop":  # which of the true endings the model's final frames pass for successes
            called, kinds = (prob > 0.5).ravel(), np.array([laptop_ending(e) for e in ends])
            groups_of = {k: kinds == k for k in LAPTOP_ENDINGS}
            groups_of[f"lid past {LID_PUSHED_OPEN:g} degrees"] = np.array([e["lid_deg"] > LID_PUSHED_OPEN for e in ends])
            r["classifier_success_by_ending"] = {k: {"share": float(m.mean()), "called_success": float(called[m].mean())
                                                     if m.any() else None} for k, m in groups_of.items()}
            print(f"   {policy}: true endings, and how many of each the classifier calls successes: " + "; ".join(
                f"{k} {v['share']:.0%} ({'-' if v['called_success'] is None else format(v['called_success'], '.0%')})"
                for k, v in r["classifier_success_by_ending"].items()), flush=True)
        if critics:
            d, wrong = roll.disagreement.mean(-1).cpu().numpy(), (prob > 0.5) != truth
            rl_reward = reward.combined_reward(roll.r_traj, roll.r_goal, *cfg.lambdas)
            ret = {lam: reward.suffix_returns(rl_reward - lam * roll.disagreement, cfg.gamma)[..., 0].cpu().numpy()
                   for lam in (0.0, cfg.lam_unc)}
            r["critic"] = {"run": critic, "disagreement": roll.disagreement.tolist(), "mean": float(d.mean()),
                           "auroc_vs_classifier_error": auroc(d, wrong),
                           "auroc_vs_classifier_error_ci95": bootstrap_ci(auroc, d, wrong), "lam_unc": cfg.lam_unc,
                           "auroc_rl_reward": _within_groups(ret[0.0], truth)[0],
                           "auroc_rl_reward_penalised": _within_groups(ret[cfg.lam_unc], truth)[0]}
            c = r["critic"]
            print(f"   {policy}: disagreement with {critic}'s world model {c['mean']:.1f} per frame; AUROC for the "
                  f"classifier's errors {c['auroc_vs_classifier_error']:.3f} {ci(c['auroc_vs_classifier_error_ci95'])}; "
                  f"--reward {cfg.reward} vs truth within groups {c['auroc_rl_reward']:.3f}, less {cfg.lam_unc:g} x "
                  f"disagreement {c['auroc_rl_reward_penalised']:.3f}", flush=True)
    res["train_s"] = world_model_train_s(run)
    res["sample_steps"] = wm.config.sample_steps if wm.config.generative else 0
    res["wm_noise"], res["wm_samples"] = cfg.wm_noise, cfg.wm_samples
    train.write_json(os.path.join(run, "fidelity.json"), res)
    return res


def world_models(runs: list, out: str | None, **options) -> dict:
    """``fidelity`` of several runs' world models in one JSON (``options``: fidelity's keywords); the
    top-level keys are those of the run whose world-model settings are train.py's defaults (the
    model a plain run trains)."""
    def settings(cfg):  # of the world model itself, not of the SFT model its policy data came from
        return {k: v for k, v in train.stage_key(cfg, "world_model").items() if k.startswith(("wm_", "play", "policy"))}
    default, models, top = settings(train.Config()), {}, {}
    for run in runs:
        at_default = settings(train.Config(**run_settings(run))) == default  # read before the long measurement
        r = models[run] = fidelity(run, **options)
        if at_default:
            top = {"default_run": run, "psnr_changing_db": r["psnr_model_changed"],
                   "copy_psnr_changing_db": r["psnr_copy_last_changed"],
                   "auroc_classifier_vs_truth": r["sft"]["auroc_classifier_vs_truth"],
                   "auroc_reward_vs_truth": r["sft"]["reward"]["combined"]["auroc_within_groups"]}
    result = {**top, "models": models}
    if out:
        save_json(out, result)
    return result


# ------------------------------------------------------------------------------------ gap pictures


def _frames(video: torch.Tensor) -> list:
    """Float video [T, V, 3, H, W] to a list of uint8 frames [V, H, W, 3]."""
    return list(video.round().clamp(0, 255).to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy())


def strip(rows: list, labels: list, scale: int = 2):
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


@torch.no_grad()
def gap(run: str, policy: str = "sft.pt", episodes: int = 2) -> list:
    """The paper's Fig. `fig:intro-gap` in the simulator: for each executed chunk of the first
    ``episodes`` held-out episodes, the WAM's imagined frames V^C, the world model's consequence
    V^W of the same actions from the same real observation, and what the simulator did, at the
    WAM's frame times (``pictures/<policy>_ep<e>_chunk<k>.png``). Returns the paths."""
    cfg, wm, _ = load_run(run)
    wam = train.load_model(os.path.join(run, policy), WorldActionModel, cfg.device).eval()
    out, tag, paths = os.path.join(run, "pictures"), os.path.splitext(policy)[0], []
    os.makedirs(out, exist_ok=True)
    env = ur5.UR5Sim(cfg.task, image_size=cfg.image_size, cameras=cfg.views, control_hz=wam.config.control_hz)
    g, times, hz = torch.Generator().manual_seed(cfg.seed), wam.video_times(), wam.config.control_hz
    w_idx = [round(t / hz * wm.config.frame_hz) - 1 for t in times]
    for ep in range(episodes):
        obs = env.reset(cfg.eval_first_seed + ep)
        hist = rollout.WorldModelHistory(wm, obs.images[None], np.append(obs.tcp, obs.gripper)[None], hz, g)
        for k in range(env.max_chunks):
            _, video_c, actions = wam.sample(obs.images[None], env.instruction, generator=g,
                                             num_steps=cfg.unipc_steps, shift=cfg.shift)
            video_w, future = hist.predict(actions)
            frames = []
            for row in actions[0].cpu().double().numpy():
                obs = env.step(row[None])
                frames.append(obs.images)
                if env.success():
                    break
            paths.append(os.path.join(out, f"{tag}_ep{ep}_chunk{k}.png"))
            strip([_frames(video_c[0, 1:]), _frames(video_w[0, w_idx]), [frames[min(t, len(frames)) - 1] for t in times]],
                  ["imagined V^C", "world model V^W", "simulator"]).save(paths[-1])
            hist.advance(rollout.as_video(np.stack(frames)).transpose(0, 1), future)
            if env.success():
                break
    print("\n".join(paths))
    return paths


# ------------------------------------------------------------------------------------ Q1


@torch.no_grad()
def paired_rollout(wam, world_model, resets: list, group_size: int, num_chunks: int, *, generator=None,
                   num_steps: int, shift: float):
    """Q1's pair from each reset (the paper's Sec. "Model-Space Video-Consequence Gap"): the WAM's
    video stream recursively conditioned on its own predictions, and the world model's
    consequences of the same action chunks from the same initial observation. Returns the two
    final frames ``[M, V, 3, S, S]`` and the actions ``[M, N, H_a, 7]`` (M = B * G)."""
    G = group_size
    instructions = [r.instruction for r in resets for _ in range(G)]
    history = rollout.WorldModelHistory(world_model, np.repeat(np.stack([r.images for r in resets]), G, 0),
                                        np.repeat(np.stack([r.pose for r in resets]), G, 0), wam.config.control_hz,
                                        generator)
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
    cfg, wm, _ = load_run(run)
    clf, clf_acc = classifier(run)
    snaps = sorted((int(f[len("sft_step"):-3]), f) for f in os.listdir(run) if f.startswith("sft_step") and f.endswith(".pt"))
    if not snaps:
        raise ValueError(f"{run} holds no SFT snapshots sft_step<k>.pt (train with --snapshot-every > 0)")
    resets = held_out_resets(cfg.task, inits, cfg.eval_first_seed + 500_000, cfg.image_size, cfg.views, goals=False)
    rows = []
    for step, name in snaps:
        wam = train.load_model(os.path.join(run, name), WorldActionModel, cfg.device).eval()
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
    train.write_json(os.path.join(run, "q1.json"), {"rows": rows, "classifier": clf_acc})
    return {"rows": rows}


# ------------------------------------------------------------------------------------ Q2


def pooled(per_seed: dict) -> dict:
    """Success, 95% Wilson interval, and time / control steps over the successes (Tables I and II)
    of per-trial outcomes ``{seed: [bool, ...]}`` with their control steps ``{seed: [int | None, ...]}``."""
    wins = [o for seed in per_seed.values() for o in seed["outcomes"]]
    steps = [s for seed in per_seed.values() for s in seed["control_steps"] if s is not None]
    k, n = sum(wins), len(wins)
    return {"success_rate": k / n, "successes": k, "episodes": n, "ci95": train.wilson(k, n),
            "seed_rates": [float(np.mean(seed["outcomes"])) for seed in per_seed.values()],
            "mean_control_steps": float(np.mean(steps)) if steps else None,
            "median_control_steps": float(np.median(steps)) if steps else None}


Q2_ARMS = ("sft", "rl_learned", "rl_sim", "action_only")


def for_seed(init_from: str | None, seed: int) -> str:
    """q2's ``--init-from`` for one training seed: ``{seed}`` in it stands for the seed."""
    return (init_from or "").replace("{seed}", str(seed))


def q2(cfg: train.Config, seeds: list, out: str, results: str, init_from: str | None = None, arms=Q2_ARMS) -> dict:
    """Q2, Tables I and II, three arms on the same held-out seeds: SFT, RL with the learned world
    model, RL with the simulator as world model (the same RL settings less ``--critic``: the
    simulator has no errors for a critic to flag), and the action-only flow policy trained on the
    same demonstrations; one run directory per arm and training seed (runs after the first share
    its demonstrations and play data, and its world model unless that saw the SFT policy's executions).
    ``init_from`` (comma-separated runs; ``{seed}`` in a path stands for the training seed) gives
    every seed's runs matching stages to start from first, e.g. finished runs of both arms, which
    are then only evaluated. ``arms`` picks a subset (e.g. SFT and RL for another world model).
    Per-trial outcomes go to ``results`` (``results/q2_<task>.json``)."""
    per_arm, first = {arm: {} for arm in arms}, os.path.join(out, f"seed{seeds[0]}")
    keep = ("outcomes", "control_steps")
    for s in seeds:
        learned, mine = os.path.join(out, f"seed{s}"), for_seed(init_from, s)
        res = train.run(replace(cfg, seed=s, out=learned, world_model="learned"), resume=True,
                        init_from=",".join(d for d in (mine, first if s != seeds[0] else "") if d))["eval"]
        got = {"sft": res["sft"], "rl_learned": res["rl"]}
        if "rl_sim" in arms:
            got["rl_sim"] = train.run(replace(cfg, seed=s, out=learned + "_sim", world_model="sim", critic=""),
                                      resume=True, init_from=",".join(d for d in (learned, mine) if d))["eval"]["rl"]
        if "action_only" in arms:
            base = train.Config(**run_settings(learned))
            if not os.path.exists(os.path.join(learned, "action_only.pt")):
                train.train_wam(base, *train.split(ur5.load_episodes(os.path.join(learned, "demos.npz"))),
                                train.Log(learned), video=False)
            got["action_only"] = train.evaluate(train.load_model(os.path.join(learned, "action_only.pt"), WorldActionModel,
                                                                 base.device), cfg.task, base.eval_episodes,
                                                base.eval_first_seed, seed=s, unipc_steps=base.unipc_steps, shift=base.shift)
        for arm in arms:
            per_arm[arm][str(s)] = {k: got[arm][k] for k in keep}
    config = {k: v for k, v in asdict(cfg).items() if k not in ("out", "seed", "world_model")}
    summary = {"task": cfg.task, "first_seed": cfg.eval_first_seed, "episodes": cfg.eval_episodes, "seeds": seeds,
               "arms": {arm: {s: r["outcomes"] for s, r in per.items()} for arm, per in per_arm.items()},
               "control_steps": {arm: {s: r["control_steps"] for s, r in per.items()} for arm, per in per_arm.items()},
               "pooled": {arm: pooled(per) for arm, per in per_arm.items()}, "config": config}
    save_json(results, summary)
    print(q2_table(summary))
    return summary


def q2_table(summary: dict) -> str:
    """Tables I and II from a q2 summary: per arm, pooled success with its interval, per-seed rates,
    and mean / median control steps (and seconds) over the successes."""
    hz = 10.0  # the control rate of the simulator and of every model here (WAMConfig.control_hz)
    lines = [f"{'arm':12s} {'success':>8s} {'95% CI':>13s} {'n':>9s}  {'per seed':22s} {'time mean/median (s)':>21s}"]
    for arm, p in summary["pooled"].items():
        ci, seeds = f"[{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}]", " ".join(f"{r:.1%}" for r in p["seed_rates"])
        t = "-" if p["mean_control_steps"] is None else f"{p['mean_control_steps'] / hz:.1f} / {p['median_control_steps'] / hz:.1f}"
        lines.append(f"{arm:12s} {p['success_rate']:8.1%} {ci:>13s} {p['successes']:4d}/{p['episodes']:<4d}  {seeds:22s} {t:>21s}")
    return "\n".join(lines)


def truth_curve(run: str, path: str | None = None) -> dict:
    """The RL stage of ``run`` replayed (the same settings, models and seeds, so the same updates)
    into ``run/truth_curve/``, with the true success of every iteration's rollouts: the simulator
    executes each member's actions from its reset state (``sim_outcomes``). With a learned world
    model it shows when the model's reward and the truth part ways (``path``, default
    ``run/truth_curve.json``)."""
    cfg, wm, train_eps = load_run(run)
    sub = replace(cfg, out=os.path.join(run, "truth_curve"))
    os.makedirs(sub.out, exist_ok=True)

    def on_rollout(roll, resets):
        return {"true_success": float(sim_outcomes(cfg.task, resets, roll.actions, cfg.image_size).mean())}

    wam = train.load_model(os.path.join(run, "sft.pt"), WorldActionModel, cfg.device)
    train.rl_stage(sub, wam, wm, train.rl_resets(cfg, train_eps, wm, wam.config.control_hz), train.Log(sub.out),
                   resume=True, on_rollout=on_rollout, demo_eps=train_eps)
    last = {r["iteration"]: r for r in train.read_metrics(os.path.join(sub.out, "metrics.jsonl"), "rl")}
    out = {"run": run, "curve": [{k: last[i][k] for k in ("iteration", "reward", "r_goal", "motion", "true_success")}
                                 for i in sorted(last)]}
    save_json(path or os.path.join(run, "truth_curve.json"), out)
    for r in out["curve"]:
        print(f"iteration {r['iteration']:3d}  goal reward {r['r_goal']:8.1f}  true success {r['true_success']:.3f}")
    return out


# ------------------------------------------------------------------------------------ Q3


def q3(run: str, rewards=("combined", "traj", "goal")) -> dict:
    """Q3, Fig. fig:reward_ablation: RL from the same SFT model, world model, sampler, FPO and
    budget as ``run``, varying only the reward composition (each in ``run/q3_<reward>``). Every
    run's curves include the classifier's model-space success."""
    cfg, wm, train_eps = load_run(run)
    clf, _ = classifier(run)

    def on_rollout(roll, resets):
        return {"model_success": model_success(clf, roll, resets).mean().item()}

    curves, finals = {}, {}
    for r in rewards:
        sub = replace(cfg, reward=r, out=os.path.join(run, f"q3_{r}"))
        os.makedirs(sub.out, exist_ok=True)
        wam = train.load_model(os.path.join(run, "sft.pt"), WorldActionModel, cfg.device)
        wam = train.rl_stage(sub, wam, wm, train.rl_resets(cfg, train_eps, wm, wam.config.control_hz),
                             train.Log(sub.out), resume=True, on_rollout=on_rollout, demo_eps=train_eps)
        last = {row["iteration"]: row for row in train.read_metrics(os.path.join(sub.out, "metrics.jsonl"), "rl")}
        curves[r] = [last[k] for k in sorted(last)]  # a resumed run may repeat an iteration
        finals[r] = train.evaluate(wam, cfg.task, cfg.eval_episodes, cfg.eval_first_seed, seed=cfg.seed,
                                   unipc_steps=cfg.unipc_steps, shift=cfg.shift)
    panels = [figure({k: ([row["iteration"] for row in rows], [row[key] for row in rows]) for k, rows in curves.items()},
                     title, "FPO iteration", key) for key, title in (("r_traj", "trajectory reward"), ("r_goal", "goal reward"),
                                                                    ("reward", "combined reward"),
                                                                    ("model_success", "model-space success"))]
    save_row(panels, os.path.join(run, "q3.png"))
    out = {"curves": curves, "sim_success": finals}
    train.write_json(os.path.join(run, "q3.json"), out)
    print(train.table(finals))
    return out


# ------------------------------------------------------------------------------------ Q4


def q4(run: str, groups: int = 8, group_size: int = 16, policy: str = "rl.pt") -> dict:
    """Q4, Figs. fig:reward and fig:reward-point: each rollout's combined reward against the
    classifier's success probability of its predicted final frame, on training and held-out
    reset states, and (what the paper could not measure) against the simulator's verdict on
    executing the same actions. AUROC of the reward for predicting either label."""
    cfg, wm, train_eps = load_run(run)
    clf, _ = classifier(run)
    wam = train.load_model(os.path.join(run, policy), WorldActionModel, cfg.device).eval()
    rng = np.random.default_rng(cfg.seed)
    splits = {"train": [rollout.resets_from(train_eps)[i] for i in rng.choice(len(train_eps), groups, replace=False)],
              "eval": held_out_resets(cfg.task, groups, cfg.eval_first_seed + 700_000, cfg.image_size, cfg.views)}
    lam_traj, lam_goal = cfg.lambdas
    out, panels = {}, []
    for name, resets in splits.items():
        roll = rollout.cross_model_rollout(wam, wm, resets, group_size, cfg.chunks, generator=torch.Generator().manual_seed(1),
                                           num_steps=cfg.unipc_steps, shift=cfg.shift, lam_traj=lam_traj, lam_goal=lam_goal,
                                           on_chunk=chunk_progress(f"[q4] {name}", cfg.chunks))
        score = roll.rewards.sum(-1).flatten().cpu().numpy()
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
    tr_score, tr_ok = np.array(out["train"]["reward"]), np.array(out["train"]["p_success"]) > 0.5
    save_row(panels[0::2] + [figure({"success": (tr_score[tr_ok], None), "failure": (tr_score[~tr_ok], None)},
                                     "train: reward by predicted outcome", "reward", "fraction", kind="hist")],
             os.path.join(run, "q4_model.png"))
    save_row(panels[1::2], os.path.join(run, "q4_sim.png"))
    train.write_json(os.path.join(run, "q4.json"), out)
    return out


# ------------------------------------------------------------------------------------ does the reward know the truth?


def _within_groups(score: np.ndarray, truth: np.ndarray):
    """Mean AUROC of ``score [B, G]`` for ``truth [B, G]`` over the groups that hold both outcomes
    (advantages are group-relative, so the ranking within a group is what RL sees), and their count."""
    both = [b for b in range(len(truth)) if 0 < truth[b].sum() < truth.shape[1]]
    return (float(np.mean([auroc(score[b], truth[b]) for b in both])) if both else float("nan")), len(both)


def rank_terms(roll: rollout.Rollout, truth: np.ndarray, cfg: train.Config) -> dict:
    """Each term's return (the trajectory term, the goal term, the combined reward of cfg's
    lambdas, all discounted from the first chunk) and its AUROC for ``truth [B, G]``."""
    both = reward.combined_reward(roll.r_traj, roll.r_goal, cfg.lam_traj, cfg.lam_goal)
    returns = {"traj": reward.suffix_returns(roll.r_traj, cfg.gamma)[..., 0], "goal": roll.r_goal,
               "combined": reward.suffix_returns(both, cfg.gamma)[..., 0]}
    out = {}
    for term, ret in returns.items():
        within, n = _within_groups(ret.cpu().numpy(), truth)
        out[term] = {"return": ret.tolist(), "auroc_within_groups": within, "groups_with_both": n,
                     "auroc_pooled": auroc(ret.cpu().numpy(), truth)}
    return out


def reward_truth(run: str, groups: int = 16, group_size: int = 16, chunks: int | None = None,
                 policy: str = "sft.pt") -> dict:
    """Before any RL: rollouts of a run's SFT policy from held-out states, with the simulator and
    with the learned world model as W, and the AUROC of each term's return (the trajectory term,
    the goal term, the combined reward of the run's lambdas) against true success. With the
    simulator the truth is its ``success()`` during the rollout; with the learned model it is the
    simulator executing the same actions open loop from the same state. ``learned_model_goal``
    scores the learned model's rollouts against goal images the model predicts itself from the
    expert's actions (``rollout.model_goals``) instead of the expert's real final frames."""
    cfg, wm, _ = load_run(run)
    wam = train.load_model(os.path.join(run, policy), WorldActionModel, cfg.device).eval()
    N, hz = chunks or cfg.chunks, wam.config.control_hz
    episodes = rollout.expert_episodes(cfg.task, groups, cfg.eval_first_seed + 800_000, cfg.image_size, cfg.views)
    resets = rollout.resets_from(episodes)
    oracle = rollout.SimulatorWorldModel(cfg.task, cfg.latent_size, cfg.views, cfg.image_size, wam.config.chunk, hz)
    out = {"groups": groups, "group_size": group_size, "chunks": N, "policy": policy, "lam_traj": cfg.lam_traj,
           "lam_goal": cfg.lam_goal, "gamma": cfg.gamma}
    for name, world in (("sim", oracle), ("learned", wm)):
        roll = rollout.cross_model_rollout(wam, world, resets, group_size, N, generator=torch.Generator().manual_seed(2),
                                           num_steps=cfg.unipc_steps, shift=cfg.shift,
                                           on_chunk=chunk_progress(f"[reward] {name}", N))
        truth = (roll.sim_success.numpy() if roll.sim_success is not None
                 else sim_outcomes(cfg.task, resets, roll.actions, cfg.image_size))
        variants = {name: roll}
        if name == "learned":
            goals = rollout.as_video(np.stack(rollout.model_goals(wm, episodes, hz, torch.Generator().manual_seed(4))))
            final = roll.video_w[:, :, -1, -1].float()
            r_goal = reward.goal_reward(final, world.resize(goals[:, 0])[:, None].expand(-1, group_size, -1, -1, -1, -1))
            variants["learned_model_goal"] = replace(roll, r_goal=r_goal)
        for key, r in variants.items():
            res = out[key] = {"success_rate": float(truth.mean()), "truth": truth.tolist(), **rank_terms(r, truth, cfg)}
            print(f"[reward] {key:18s} true success {res['success_rate']:.2f}; AUROC within groups (groups with both "
                  f"outcomes) traj {res['traj']['auroc_within_groups']:.3f}, goal {res['goal']['auroc_within_groups']:.3f}, "
                  f"combined {res['combined']['auroc_within_groups']:.3f} ({res['combined']['groups_with_both']}/{groups}); "
                  f"pooled traj {res['traj']['auroc_pooled']:.3f}, goal {res['goal']['auroc_pooled']:.3f}, "
                  f"combined {res['combined']['auroc_pooled']:.3f}", flush=True)
    return out


def gather(runs: list, out: str) -> dict:
    """One table of finished runs (a settings sweep, or the seeds of one setting): the settings in
    which each run differs from the first, its RL curve (reward, true success with the simulator as
    W, critic disagreement, clip fraction, approx KL, FPO steps, the policy's CFM loss on its own
    samples), the per-trial outcomes of its evaluations, and each arm pooled over the runs (`pooled`)."""
    base, rows = None, []
    for run in runs:
        cfg = run_settings(run)
        base = base or cfg
        curve = train.read_metrics(os.path.join(run, "metrics.jsonl"), "rl")
        last = {r["iteration"]: r for r in curve}  # a resumed run may repeat an iteration
        evals = json.load(open(os.path.join(run, "summary.json")))["eval"]
        rows.append({"run": run, "settings": {k: v for k, v in cfg.items() if v != base[k] and k != "out"},
                     "config": cfg, "curve": [{k: last[i].get(k) for k in ("iteration", "reward", "r_traj", "r_goal", "motion",
                                                                            "sim_success", "disagreement", "clip_frac",
                                                                            "approx_kl", "fpo_steps", "loss_old")}
                                              for i in sorted(last)],
                     "eval": {arm: {k: r[k] for k in ("first_seed", "outcomes", "control_steps", "end_states") if k in r}
                              for arm, r in evals.items()}})
        e = rows[-1]["eval"]
        sims = [c["sim_success"] for c in rows[-1]["curve"] if c["sim_success"] is not None]
        print(f"{run:40s} {json.dumps(rows[-1]['settings']):60s} sft {np.mean(e['sft']['outcomes']):6.1%}  rl "
              f"{np.mean(e['rl']['outcomes']):6.1%} (n={len(e['rl']['outcomes'])})" + (
                  f"  sim success {sims[0]:.2f} -> {sims[-1]:.2f}" if sims else ""), flush=True)
    pool = {arm: pooled({r["run"]: r["eval"][arm] for r in rows}) for arm in ("sft", "rl")}
    print("pooled  " + "  ".join(f"{arm} {p['success_rate']:.1%} [{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}] "
                                 f"({p['successes']}/{p['episodes']})" for arm, p in pool.items()), flush=True)
    save_json(out, {"runs": rows, "pooled": pool})
    return {"runs": rows, "pooled": pool}


LAPTOP_ENDINGS = ("success", "shut, base moved", "open, base in place", "open, base moved")
LID_PUSHED_OPEN = 115.0  # degrees: beyond any reset's opening (95..115), toward the stop near 120


def laptop_ending(state: dict) -> str:
    """Which of ``success()``'s two tests an episode's end state (``UR5Sim.success_parts``) passes:
    one of ``LAPTOP_ENDINGS``."""
    shut, still = state["lid_shut"], state["base_in_place"]
    return LAPTOP_ENDINGS[0 if shut and still else 1 if shut else 2 if still else 3]


def endings(arms: dict, episodes: int, out: str) -> dict:
    """How the laptop's episodes end, arm by arm (``arms``: name -> checkpoints, e.g. one per
    training seed): each checkpoint evaluated on its run's held-out seeds with its run's sampling
    seed (``train.evaluate``, so a run's own sft.pt and rl.pt repeat its summary.json), each
    episode's end state sorted by ``laptop_ending``, and the shares pooled over an arm's checkpoints."""
    res = {"episodes": episodes, "arms": {}}
    for name, paths in arms.items():
        per = {}
        for path in paths:
            run = os.path.dirname(path)
            cfg = run_settings(run)
            if cfg["task"] != "laptop":
                raise ValueError(f"{path}: a {cfg['task']} run; endings tells the laptop's failures apart")
            print(f"[endings] {name}: {path}, {episodes} held-out episodes ...", flush=True)
            wam = train.load_model(path, WorldActionModel, cfg["device"])
            e = train.evaluate(wam, cfg["task"], episodes, cfg["eval_first_seed"], seed=cfg["seed"],
                               unipc_steps=cfg["unipc_steps"], shift=cfg["shift"])
            arm = os.path.splitext(os.path.basename(path))[0]
            summary = json.load(open(os.path.join(run, "summary.json")))["eval"].get(arm, {}) \
                if os.path.isfile(os.path.join(run, "summary.json")) else {}
            per[path] = {"outcomes": e["outcomes"], "end_states": e["end_states"],
                         "endings": [laptop_ending(s) for s in e["end_states"]],
                         "same_as_summary": summary.get("outcomes") == e["outcomes"] if summary else None}
        ends = [k for r in per.values() for k in r["endings"]]
        res["arms"][name] = {"checkpoints": per, "shares": {k: ends.count(k) / len(ends) for k in LAPTOP_ENDINGS}}
    print(f"{'arm':28s}" + "".join(f"{k:>22s}" for k in LAPTOP_ENDINGS) + "  repeats summary.json")
    for name, a in res["arms"].items():
        same = [r["same_as_summary"] for r in a["checkpoints"].values()]
        print(f"{name:28s}" + "".join(f"{a['shares'][k]:22.1%}" for k in LAPTOP_ENDINGS) + f"  {same}")
    save_json(out, res)
    return res


def lids(run: str, out: str, past: float = LID_PUSHED_OPEN) -> dict:
    """Which lid angles the world model of a laptop run was trained on: each of its training
    episodes (the train split of the demonstrations, play data and, with ``--policy-episodes``, the
    SFT policy's episodes) replayed open loop in UR5Sim from its seed, every control step's lid angle
    read. Per source: how many replays repeat the recorded success of every step, and the share of
    episodes whose lid passes ``past`` degrees (pushed further open), ends there, ends shut, and of frames past it. ``endings`` gives the
    same shares for a policy's held-out episodes."""
    if run_settings(run)["task"] != "laptop":
        raise ValueError(f"{run}: not a laptop run; lids reads the laptop's lid")
    env = ur5.UR5Sim("laptop", image_size=16, cameras=("front",))  # the images are not read
    res = {"run": run, "past_deg": past, "sources": {}}
    for name in ("demos", "play", "policy"):
        path = os.path.join(run, f"{name}.npz")
        if not os.path.isfile(path):
            continue
        eps, lid, shut, same = train.split(ur5.load_episodes(path))[0], [], [], 0
        for ep in eps:
            env.reset(int(ep["seed"]))
            parts, ok = [env.success_parts()], [env.success()]
            for a in np.asarray(ep["actions"], np.float64):
                env.step(a[None])
                parts.append(env.success_parts())
                ok.append(env.success())
            lid.append(np.array([q["lid_deg"] for q in parts]))
            shut.append(parts[-1]["lid_shut"])
            same += ok == np.asarray(ep["successes"], bool).tolist()
        r = res["sources"][name] = {
            "episodes": len(eps), "replays_recorded": same,
            "passes": float(np.mean([d.max() > past for d in lid])), "ends_past": float(np.mean([d[-1] > past for d in lid])),
            "ends_shut": float(np.mean(shut)),
            "frames_past": float(np.mean(np.concatenate(lid) > past)), "end_deg": [float(d[-1]) for d in lid]}
        print(f"[lids] {name}: {r['episodes']} training episodes ({same} replays repeat their recorded successes); "
              f"lid past {past:g} deg at some step in {r['passes']:.1%}, at the end in {r['ends_past']:.1%}, shut at "
              f"the end in {r['ends_shut']:.1%}; frames past {past:g} deg {r['frames_past']:.1%}", flush=True)
    save_json(out, res)
    return res


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar test of paired trials: of the ``b + c`` discordant ones (``b`` won only
    by one policy, ``c`` only by the other), the Binomial(b + c, 1/2) probability of a split at least
    as uneven, doubled."""
    n = b + c
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n) if n else 1.0


def paired(a_path: str, b_path: str, arm: str = "rl") -> dict:
    """Two ``gather`` tables compared trial by trial on the same held-out trials (run i of one
    against run i of the other): how many of ``arm``'s trials succeed with both, only with A, only
    with B, the exact McNemar p of the difference, and whether the two SFT arms agree trial by trial
    (then both started from the same SFT models and the runs differ only in what came after)."""
    a, b = (json.load(open(p)) for p in (a_path, b_path))
    if len(a["runs"]) != len(b["runs"]):
        raise ValueError(f"{a_path} holds {len(a['runs'])} runs, {b_path} {len(b['runs'])}")
    counts, same_sft = {"both": 0, "a_only": 0, "b_only": 0, "neither": 0}, True
    for ra, rb in zip(a["runs"], b["runs"]):
        for name in ("sft", arm):
            ea, eb = ra["eval"][name], rb["eval"][name]
            if ea["first_seed"] != eb["first_seed"] or len(ea["outcomes"]) != len(eb["outcomes"]):
                raise ValueError(f"{ra['run']} and {rb['run']} were not evaluated on the same held-out trials")
        same_sft &= ra["eval"]["sft"]["outcomes"] == rb["eval"]["sft"]["outcomes"]
        for x, y in zip(ra["eval"][arm]["outcomes"], rb["eval"][arm]["outcomes"]):
            counts["both" if x and y else "a_only" if x else "b_only" if y else "neither"] += 1
    res = {**counts, "trials": sum(counts.values()), "mcnemar_p": mcnemar_exact(counts["a_only"], counts["b_only"]),
           "same_sft": same_sft}
    print(f"{arm}: {res['both']} both, {res['a_only']} only A ({a_path}), {res['b_only']} only B ({b_path}), "
          f"{res['neither']} neither, of {res['trials']}; exact McNemar p = {res['mcnemar_p']:.3g}; "
          f"SFT arms {'agree' if same_sft else 'differ'} trial by trial", flush=True)
    return res


def curves(paths: list, last: int = 8) -> list:
    """The curve-derived columns of docs/results.md's tables, from ``gather`` tables: per run the
    held-out success of both arms, the policy's CFM loss on its own samples (first -> last), the
    simulator's success of the training rollouts (peak, its iteration, mean of the last ``last``
    iterations; with the simulator as W), the critics' disagreement (first -> max -> mean of the
    last ``last``), the reward (mean of the first ``last`` -> of the last ``last``), and the approx
    KL and clip fraction (median and max over iterations)."""
    rows = []
    for path in paths:
        for run in json.load(open(path))["runs"]:
            c = run["curve"]

            def col(k):
                return [r[k] for r in c if r.get(k) is not None]

            row = {"run": run["run"], **{arm: float(np.mean(run["eval"][arm]["outcomes"])) for arm in ("sft", "rl")}}
            text = [f"{row['run']:40s} sft {row['sft']:6.1%}  rl {row['rl']:6.1%}"]
            if lo := col("loss_old"):
                row["loss_old"] = [lo[0], lo[-1]]
                text.append(f"loss_old {lo[0]:.2f} -> {lo[-1]:.2f}")
            if sim := [r for r in c if r.get("sim_success") is not None]:
                best = max(sim, key=lambda r: r["sim_success"])
                row["sim_success"] = {"peak": best["sim_success"], "at": best["iteration"],
                                      "last": float(np.mean([r["sim_success"] for r in sim[-last:]]))}
                text.append("sim success peak {peak:.2f} ({at}), last {last:.2f}".format(**row["sim_success"]))
            if dis := col("disagreement"):
                row["disagreement"] = [dis[0], max(dis), float(np.mean(dis[-last:]))]
                text.append("disagreement {:.0f} -> {:.0f} -> {:.0f}".format(*row["disagreement"]))
            if rew := col("reward"):
                row["reward"] = [float(np.mean(rew[:last])), float(np.mean(rew[-last:]))]
                text.append("reward {:.0f} -> {:.0f}".format(*row["reward"]))
            for k in ("approx_kl", "clip_frac"):
                if v := col(k):
                    row[k] = [float(np.median(v)), max(v)]
                    text.append(f"{k} median {row[k][0]:.2g} max {row[k][1]:.2g}")
            rows.append(row)
            print("  ".join(text), flush=True)
    return rows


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
    ur5.atomic_write(path, lambda f: row.save(f, format="PNG"))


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


def bench(run: str | None = None, cfg: train.Config | None = None) -> dict:
    """Speed claims measured side by side in one process (see the README's Results): batched vs
    per-member rollouts, the FPO update with the trunk cached vs recomputed, UniPC vs Euler on a
    learned WAM (with ``run``: a run directory holding sft.pt, world_model.pt and demos.npz),
    simulator frames/s with fast vs default visual settings, SFT throughput against matmul peak.
    ``cfg`` gives the model sizes (default: the full run's)."""
    cfg = (cfg or train.Config()).resolved()
    torch.manual_seed(0)
    if run:
        wam = train.load_model(os.path.join(run, "sft.pt"), WorldActionModel)
        wm = train.load_model(os.path.join(run, "world_model.pt"), ActionConditionedWorldModel).freeze()
        demos = ur5.load_episodes(os.path.join(run, "demos.npz"))[:8]
    else:
        wam, wm = WorldActionModel(cfg.wam_config()), ActionConditionedWorldModel(cfg.wm_config()).freeze()
        demos = ur5.collect(cfg.task, 8, train.DEMO_SEED, "expert", cfg.image_size, cfg.views, log=lambda *a: None)
        wam.set_action_stats(np.concatenate([e["actions"] for e in demos]))
    wam.eval()
    resets, out = rollout.resets_from(demos), {}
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
        seconds[reuse] = _timed(lambda: train.fpo_update(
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
    (fr, fs), (dr, ds) = ur5.sim_speed(cfg.task).values()
    out["sim_frames_per_s_per_view"] = {"fast": 1 / fs, "default": 1 / ds, "ratio": ds / fs,
                                        "render_only_fast": 1 / fr, "render_only_default": 1 / dr}
    model = WorldActionModel(cfg.wam_config())
    model.set_action_stats(np.concatenate([e["actions"] for e in demos]))
    data = rollout.Chunks(demos, model.config, cfg.wm_config())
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


# The short run both ways: the full run's models, batches and RL settings, few steps, one RL iteration.
PROCESSES_RUN = dict(train.FORMER_DEFAULTS, demos=10, play_episodes=10, sft_steps=100, wm_steps=100,  # the 8x8 model
                     val_every=50, snapshot_every=0, iterations=1, eval_episodes=16)


def processes(out: str, procs: int = 2, threads: int = 2, repeat: int = 3) -> dict:
    """1 process x ``threads`` threads against ``procs`` processes (torchrun, gloo) x ``threads /
    procs`` threads, side by side: the same short ``train.py`` run made both ways into ``out/<way>``,
    alternately ``repeat`` times; per way the median seconds of each stage and of the RL
    iteration's rollout and update (from summary.json and metrics.jsonl), and every repeat's."""
    flags = sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in PROCESSES_RUN.items()), ["--device", "cpu"])
    ways = {f"1x{threads}": ([sys.executable, "train.py"], 1, threads),
            f"{procs}x{threads // procs}": ([sys.executable, "-m", "torch.distributed.run", "--standalone",
                                             f"--nproc_per_node={procs}", "train.py"], procs, threads // procs)}
    runs = {way: [] for way in ways}
    for rep in range(repeat):
        for way, (cmd, _, n) in ways.items():
            run = os.path.join(out, way)
            print(f"== {way}, repeat {rep + 1}/{repeat}: {' '.join(cmd)} ... (OMP_NUM_THREADS={n})", flush=True)
            subprocess.run(cmd + flags + ["--out", run, "--overwrite"], check=True,
                           env={**os.environ, "OMP_NUM_THREADS": str(n)}, cwd=os.path.dirname(os.path.abspath(__file__)))
            rl = next(r for r in map(json.loads, open(os.path.join(run, "metrics.jsonl"))) if r["stage"] == "rl")
            runs[way].append({**json.load(open(os.path.join(run, "summary.json")))["wall_s"],
                              "rl rollout": rl["rollout_s"], "rl update": rl["update_s"]})
    return {"settings": PROCESSES_RUN, "repeat": repeat, "ways": {way: {
        "processes": k, "threads_each": n, "repeats": runs[way],
        "median_s": {key: float(np.median([r[key] for r in runs[way]])) for key in runs[way][0]}}
        for way, (_, k, n) in ways.items()}}


def print_processes(res: dict) -> None:
    ways = list(res["ways"])
    print(f"median of {res['repeat']} (s)" + "".join(f"{w + ' (procs x threads)':>26s}" for w in ways) +
          f"{'speed-up':>10s}")
    for k in res["ways"][ways[0]]["median_s"]:
        a, b = (res["ways"][w]["median_s"][k] for w in ways)
        print(f"{k:22s}{a:26.1f}{b:26.1f}{a / b:10.2f}")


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

COMMANDS = {
    "q1": "Q1: imagined vs world-model success at the SFT snapshots of a run (q1.json, q1.png)",
    "q2": "Q2: SFT, RL with the learned world model, RL with the simulator as world model, and the action-only "
          "baseline, for several training seeds (results/q2_<task>.json)",
    "q3": "Q3: RL with the trajectory-only and goal-only rewards from a run's SFT model (q3.json, q3.png)",
    "q4": "Q4: reward vs predicted and true success of rollouts of a run's RL policy (q4.json, q4_*.png)",
    "reward": "before RL: AUROC of each reward term against true success, simulator vs learned world model "
              "(reward_truth.json)",
    "gather": "one table of finished runs, e.g. a settings sweep (results JSON with per-trial outcomes)",
    "paired": "two gathered tables compared trial by trial on the same held-out trials (exact McNemar test)",
    "curves": "the curve-derived columns of docs/results.md's tables (loss_old, disagreement, ...) from gathered tables",
    "fidelity": "world models against the simulator: PSNR, classifier and reward AUROC vs the truth, training time",
    "gap": "imagined / world-model / simulator strips of held-out episodes (pictures/*.png)",
    "bench": "speed measured side by side in one run (bench.json)",
    "curve": "a run's RL replayed with the true success of every iteration's rollouts (truth_curve.json)",
    "endings": "how the laptop's episodes end (lid shut, base moved), arm by arm, from re-evaluated checkpoints",
    "lids": "which lid angles a laptop run's world model was trained on: its training episodes replayed in the simulator",
    "processes": "1 process x 2 threads against 2 processes x 1 thread (torchrun) on the same short run",
}


def _positive(name):
    def parse(text):
        value = int(text)
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be >= 1, got {value}")
        return value

    return parse


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    top = argparse.ArgumentParser(prog="experiments.py", description="The experiments of the Results section; "
                                  "each reads a finished run directory of 'python train.py'.",
                                  epilog="\n".join(f"  {k:9s} {v}" for k, v in COMMANDS.items()),
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    top.add_argument("command", choices=list(COMMANDS), help="the experiment (each has its own --help)")
    if not argv or argv[0] not in COMMANDS:
        top.parse_args(argv[:1])
    cmd, rest = argv[0], argv[1:]
    if cmd == "q2":
        p = train.config_parser("experiments.py q2", COMMANDS[cmd] + ". Takes every flag of train.py.")
        p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default 0 1 2)")
        p.add_argument("--results", default=None, help="per-trial outcomes (default results/q2_<task>.json)")
        p.add_argument("--init-from", default=None, metavar="DIR[,DIR...]", help="runs whose matching stages every "
                       "seed starts from ({seed} in a path stands for the seed, e.g. runs/a/seed{seed},runs/b/seed{seed} "
                       "with finished runs of both RL arms; each stage from the first directory that has it)")
        p.add_argument("--arms", nargs="+", choices=Q2_ARMS, default=list(Q2_ARMS),
                       help="the arms to run (default all; sft and rl_learned come from one run)")
        a = p.parse_args(rest)
        for seed in a.seeds:
            train.check_init_from(p, for_seed(a.init_from, seed))
        try:
            cfg = train.config_from(a).resolved()
        except ValueError as err:
            p.error(str(err))
        out = a.out or os.path.join("runs", f"q2_{cfg.task}")
        try:
            return q2(replace(cfg, out=out), a.seeds, out, a.results or os.path.join("results", f"q2_{cfg.task}.json"),
                      a.init_from, tuple(a.arms))
        except train.RunError as err:
            p.error(str(err))
    if cmd == "gather":
        p = argparse.ArgumentParser(prog="experiments.py gather", description=COMMANDS[cmd])
        p.add_argument("--runs", nargs="+", required=True, help="finished run directories (the first is the base)")
        p.add_argument("--out", required=True, help="the JSON file to write")
        a = p.parse_args(rest)
        for run in a.runs:
            if not os.path.isfile(os.path.join(run, "summary.json")):
                p.error(f"--runs: {run!r} is not a finished run directory (no summary.json)")
        return gather(a.runs, a.out)
    if cmd == "paired":
        p = argparse.ArgumentParser(prog="experiments.py paired", description=COMMANDS[cmd])
        p.add_argument("--a", required=True, help="a results JSON written by 'experiments.py gather'")
        p.add_argument("--b", required=True, help="another, with as many runs, evaluated on the same trials")
        p.add_argument("--arm", choices=("sft", "rl"), default="rl", help="the arm compared (default rl)")
        a = p.parse_args(rest)
        for path in (a.a, a.b):
            if not os.path.isfile(path):
                p.error(f"{path!r}: no such file")
        try:
            return paired(a.a, a.b, a.arm)
        except (ValueError, KeyError) as err:
            p.error(f"not two gather tables of the same trials: {err}")
    if cmd == "curves":
        p = argparse.ArgumentParser(prog="experiments.py curves", description=COMMANDS[cmd])
        p.add_argument("--results", nargs="+", required=True, help="results JSON files written by 'experiments.py gather'")
        p.add_argument("--last", type=_positive("--last"), default=8, help="iterations the late means span (default 8)")
        a = p.parse_args(rest)
        for path in a.results:
            if not os.path.isfile(path):
                p.error(f"{path!r}: no such file")
        try:
            return curves(a.results, a.last)
        except (ValueError, KeyError, TypeError) as err:
            p.error(f"not a gather table: {err}")
    if cmd == "endings":
        p = argparse.ArgumentParser(prog="experiments.py endings", description=COMMANDS[cmd] + ": each failure told "
                                    "apart by which of the two tests of success (lid below 3 degrees, base within "
                                    "2 cm of its reset) it fails")
        p.add_argument("--arm", nargs="+", action="append", required=True, metavar=("NAME", "CHECKPOINT"),
                       help="a name and its checkpoints (e.g. one per training seed: DIR/sft.pt or DIR/rl.pt of "
                            "finished laptop runs); repeat for each arm")
        p.add_argument("--eval-episodes", type=_positive("--eval-episodes"), default=200,
                       help="held-out episodes per checkpoint, from each run's first evaluation seed (default 200)")
        p.add_argument("--out", required=True, help="the JSON file to write (per episode end states)")
        a = p.parse_args(rest)
        arms = {}
        for name, *paths in a.arm:
            if not paths or name in arms:
                p.error(f"--arm {name}: give a new name and at least one checkpoint")
            for path in paths:
                if not (os.path.isfile(path) and os.path.isfile(os.path.join(os.path.dirname(path), "config.json"))):
                    p.error(f"--arm {name}: {path!r} is not a checkpoint in a run directory")
            arms[name] = paths
        try:
            return endings(arms, a.eval_episodes, a.out)
        except ValueError as err:
            p.error(str(err))
    if cmd == "processes":
        p = argparse.ArgumentParser(prog="experiments.py processes", description=COMMANDS[cmd] + ": the full run's "
                                    "models and RL settings, " + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in
                                                                          PROCESSES_RUN.items()))
        p.add_argument("--procs", type=_positive("--procs"), default=2, help="processes of the parallel way (default 2)")
        p.add_argument("--threads", type=_positive("--threads"), default=2,
                       help="threads in all, split over the processes (default 2)")
        p.add_argument("--repeat", type=_positive("--repeat"), default=3, help="runs of each way, alternating "
                       "(default 3; the medians are reported)")
        p.add_argument("--dir", default=os.path.join("runs", "processes"), help="the two runs (default runs/processes)")
        p.add_argument("--out", default=None, help="JSON file (default DIR/processes.json)")
        a = p.parse_args(rest)
        if a.threads % a.procs:
            p.error(f"--threads {a.threads} must be a multiple of --procs {a.procs}")
        res = processes(a.dir, a.procs, a.threads, a.repeat)
        print_processes(res)
        save_json(a.out or os.path.join(a.dir, "processes.json"), res)
        return res
    if cmd == "fidelity":
        p = argparse.ArgumentParser(prog="experiments.py fidelity", description=COMMANDS[cmd])
        p.add_argument("--runs", nargs="+", required=True, help="finished run directories, one world model each")
        p.add_argument("--sample-steps", type=_positive("--sample-steps"), default=None,
                       help="UniPC steps of a generative world model (default: the one it was trained with)")
        p.add_argument("--groups", type=_positive("--groups"), default=16, help="held-out reset states (default 16)")
        p.add_argument("--group-size", type=_positive("--group-size"), default=16, help="rollouts per state (default 16)")
        p.add_argument("--rl-policy", default=None, help="the RL policy whose rollouts are judged (default: each run's "
                       "rl.pt), e.g. one trained with the simulator as world model, the same for every world model")
        p.add_argument("--clips-from", default=None, help="also the PSNR on this run's held-out play clips (same "
                       "task, image size and cameras), to compare models trained on different play data")
        p.add_argument("--critic", default=None, help="a run with a second world model (e.g. another --wm-seed): "
                       "per rollout its disagreement with each run's, and how well that flags the classifier's errors")
        p.add_argument("--wm-noise", choices=("member", "group"), default=None, help="a generative world model's "
                       "sampling noise: each rollout its own (member) or one per group (group), as train.py's "
                       "--wm-noise (default: each run's own)")
        p.add_argument("--wm-samples", type=_positive("--wm-samples"), default=None, help="a generative world model's "
                       "consequences per chunk, the reward terms averaged over them, as train.py's --wm-samples "
                       "(default: each run's own)")
        p.add_argument("--out", default=None, help="one JSON of all the runs (e.g. results/world_model_laptop.json)")
        a = p.parse_args(rest)
        for run in a.runs + [r for r in (a.clips_from, a.critic) if r]:
            if not os.path.isfile(os.path.join(run, "summary.json")):
                p.error(f"--runs/--clips-from/--critic: {run!r} is not a finished run directory (no summary.json)")
        if a.clips_from:
            keys = ("task", "image_size", "cameras")
            theirs = {k: run_settings(a.clips_from)[k] for k in keys}
            for run in a.runs:
                if {k: run_settings(run)[k] for k in keys} != theirs:
                    p.error(f"--clips-from: {a.clips_from!r} was made with {theirs}, {run!r} is not")
        return world_models(a.runs, a.out, groups=a.groups, group_size=a.group_size, sample_steps=a.sample_steps,
                            rl_policy=a.rl_policy, clips_from=a.clips_from, critic=a.critic, wm_noise=a.wm_noise,
                            wm_samples=a.wm_samples)
    p = argparse.ArgumentParser(prog=f"experiments.py {cmd}", description=COMMANDS[cmd])
    p.add_argument("--run", required=cmd != "bench", default=None, help="a finished run directory of 'python train.py'"
                   + (" (default: untrained models, no sampler row)" if cmd == "bench" else ""))
    if cmd == "q1":
        p.add_argument("--inits", type=_positive("--inits"), default=20, help="held-out initial states (default 20)")
        p.add_argument("--per-init", type=_positive("--per-init"), default=5, help="paired rollouts per state (default 5)")
        p.add_argument("--chunks", type=_positive("--chunks"), default=5, help="chunks per rollout (default 5)")
    if cmd == "q4":
        p.add_argument("--groups", type=_positive("--groups"), default=8, help="reset states per split (default 8)")
        p.add_argument("--group-size", type=_positive("--group-size"), default=16, help="rollouts per state (default 16)")
    if cmd == "reward":
        p.add_argument("--groups", type=_positive("--groups"), default=16, help="held-out reset states (default 16)")
        p.add_argument("--group-size", type=_positive("--group-size"), default=16, help="rollouts per state (default 16)")
        p.add_argument("--chunks", type=_positive("--chunks"), default=None, help="N (default: the run's)")
        p.add_argument("--out", default=None, help="JSON file (default RUN/reward_truth.json)")
    if cmd == "gap":
        p.add_argument("--policy", default="sft.pt", help="checkpoint in the run directory (default sft.pt)")
        p.add_argument("--episodes", type=_positive("--episodes"), default=2, help="held-out episodes (default 2)")
    if cmd == "bench":
        p.add_argument("--out", default=None, help="JSON file (default RUN/bench.json, runs/bench.json without --run)")
    if cmd == "curve":
        p.add_argument("--out", default=None, help="JSON file (default RUN/truth_curve.json)")
    if cmd == "lids":
        p.description += (": how often the lid is pushed further open, past any reset's opening, or shut (compare "
                          "endings); --run is a laptop run (its demos.npz, play.npz, policy.npz are replayed)")
        p.add_argument("--out", required=True, help="the JSON file to write (with each episode's final lid angle)")
    a = p.parse_args(rest)
    if a.run is not None and not os.path.isfile(os.path.join(a.run, "config.json")):
        p.error(f"--run {a.run!r}: not a run directory (no config.json)")
    if cmd == "lids":
        try:
            return lids(a.run, a.out)
        except ValueError as err:
            p.error(str(err))
    if cmd == "bench":
        res = bench(a.run)
        print_bench(res)
        path = a.out or os.path.join(a.run or "runs", "bench.json")
        save_json(path, res)
        return res
    if cmd == "q1":
        return q1(a.run, a.inits, a.per_init, a.chunks)
    if cmd == "curve":
        if run_settings(a.run)["world_model"] == "sim":
            p.error(f"--run {a.run!r}: RL with the simulator as world model; its metrics.jsonl already holds the "
                    "true success of every iteration (sim_success)")
        return truth_curve(a.run, a.out)
    if cmd == "q4":
        return q4(a.run, a.groups, a.group_size)
    if cmd == "gap":
        return gap(a.run, a.policy, a.episodes)
    if cmd == "reward":
        res = reward_truth(a.run, a.groups, a.group_size, a.chunks)
        path = a.out or os.path.join(a.run, "reward_truth.json")
        save_json(path, res)
        return res
    return q3(a.run)


if __name__ == "__main__":
    main()
