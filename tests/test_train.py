import copy
import json
import os
import shutil
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

import rollout
import train
import ur5
from wam import WorldActionModel
from world_model import ActionConditionedWorldModel

# With the paper's update, so that the tests below set its variants against it.
MICRO = replace(train.Config(), **train.PAPER_UPDATE, demos=5, play_episodes=5, policy_episodes=0, latent_size=16,
                wam_width=32, wam_depth=1, head_width=32, head_depth=1, sft_steps=2, sft_batch=4, val_every=2,
                wm_arch="patch", wm_width=32, wm_coords=0, wm_depth=1, wm_steps=2, wm_batch=4, iterations=2, groups=2,
                group_size=2, chunks=2, epochs=2, minibatch=3, unipc_steps=2, eval_episodes=1, rl_lr=1e-3,
                snapshot_every=1)


def fake_episode(T=12, seed=0, V=len(MICRO.views)):
    """Frame t is the flat colour t; actions are joint targets near home, gripper t/T."""
    rng = np.random.default_rng(seed)
    images = np.broadcast_to(np.arange(T + 1, dtype=np.uint8)[:, None, None, None, None], (T + 1, V, 16, 16, 3)).copy()
    q = ur5.HOME + 0.01 * np.cumsum(rng.normal(size=(T, 6)), 0)
    actions = np.column_stack([q, np.arange(T) / T])
    joints = np.vstack([ur5.HOME, q])
    return {"images": images, "actions": actions, "joints": joints, "gripper": np.append(0.0, actions[:, 6]),
            "tcp": ur5.tcp_pose(joints), "instruction": "close the laptop", "success": True}


def test_split_is_four_to_one_by_episode():
    train_eps, test_eps = train.split(list(range(10)))
    assert train_eps == [0, 1, 2, 3, 5, 6, 7, 8] and test_eps == [4, 9]


def micro_models(cfg):
    torch.manual_seed(0)
    wam = WorldActionModel(cfg.wam_config())
    wm = ActionConditionedWorldModel(cfg.wm_config())
    with torch.no_grad():
        for p in list(wam.parameters()) + list(wm.parameters()):
            p.normal_(0, 0.05)
    return wam, wm.freeze()


def micro_resets():
    return rollout.resets_from([fake_episode(12, s) for s in range(3)])


def test_rl_updates_only_the_action_head_and_resumes_exactly(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path / "a")).resolved()
    wam, wm = micro_models(cfg)
    video0 = [p.clone() for p in wam.video_parameters()]
    action0 = [p.clone() for p in wam.action_parameters()]
    wm0 = [p.clone() for p in wm.parameters()]
    train.rl_stage(cfg, wam, wm, micro_resets(), train.Log(cfg.out), resume=False)
    assert all(torch.equal(a, b) for a, b in zip(video0, wam.video_parameters()))
    assert all(torch.equal(a, b) for a, b in zip(wm0, wm.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(action0, wam.action_parameters()))
    rows = [json.loads(line) for line in open(os.path.join(cfg.out, "metrics.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2]
    for key in ("r_traj", "r_goal", "reward", "adv_mean", "adv_std", "ratio_min", "ratio_max", "clip_frac",
                "approx_kl", "rollout_s", "update_s"):
        assert all(np.isfinite(r[key]) for r in rows), key
    assert rows[0]["ratio_min"] <= 1.0 <= rows[0]["ratio_max"]
    # Killed after one iteration, then resumed: the same metrics and the same weights.
    cfg_b = replace(cfg, out=str(tmp_path / "b"))
    wam_b, _ = micro_models(cfg_b)
    train.rl_stage(replace(cfg_b, iterations=1), wam_b, wm, micro_resets(), train.Log(cfg_b.out), resume=False)
    wam_c, _ = micro_models(cfg_b)
    train.rl_stage(cfg_b, wam_c, wm, micro_resets(), train.Log(cfg_b.out), resume=True)
    rows_b = [json.loads(line) for line in open(os.path.join(cfg_b.out, "metrics.jsonl"))]
    drop = ("rollout_s", "update_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in rows_b] == \
           [{k: v for k, v in r.items() if k not in drop} for r in rows]
    assert all(torch.equal(a, b) for a, b in zip(wam_c.state_dict().values(), wam.state_dict().values()))


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    wam, _ = micro_models(MICRO)
    path = tmp_path / "rl.pt"
    train.save_model(str(path), wam, iteration=1)
    before = path.read_bytes()

    def crash(obj, f, *a, **k):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        train.save_model(str(path), wam, iteration=2)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["rl.pt"]  # no temporary file left behind


def test_reused_trunk_gives_the_same_update(tmp_path):
    cfg = MICRO.resolved()
    results = []
    for reuse in (True, False):
        wam, wm = micro_models(cfg)
        wam.freeze_video()
        opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
        row, _ = train.rl_iteration(cfg, wam, wm, micro_resets(), opt, 0, reuse_trunk=reuse)
        results.append((row, [p.detach().clone() for p in wam.action_parameters()]))
    (a, pa), (b, pb) = results
    assert a["objective"] == pytest.approx(b["objective"], rel=1e-5)
    assert all(torch.allclose(x, y, atol=1e-6) for x, y in zip(pa, pb))


def test_target_kl_ends_the_update_at_the_first_minibatch_past_it():
    cfg = MICRO.resolved()
    runs = {}
    for target in (0.0, 1e-12, 1e9):
        wam, wm = micro_models(cfg)
        wam.freeze_video()
        opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
        row, _ = train.rl_iteration(replace(cfg, target_kl=target), wam, wm, micro_resets(), opt, 0)
        runs[target] = (row, [p.detach().clone() for p in wam.action_parameters()])
    chunks = cfg.groups * cfg.group_size * cfg.chunks
    assert runs[0.0][0]["fpo_steps"] == cfg.epochs * -(-chunks // cfg.minibatch)
    assert runs[1e-12][0]["fpo_steps"] == 1  # the first step moves the policy past any positive target
    same = [k for k in runs[0.0][0] if not k.endswith("_s")]  # all but the timings
    assert [runs[1e9][0][k] for k in same] == [runs[0.0][0][k] for k in same]  # a target never reached changes nothing
    assert all(torch.equal(x, y) for x, y in zip(runs[1e9][1], runs[0.0][1]))


def test_fpo_plus_plus_changes_apart_pair_each_ratio_with_each_surrogate():
    # SPO's pull-back acts only where A < 0: with the negative advantages set to zero "probes" must
    # update as "fpo++" and "spo" as "fpo"; with both signs the per-probe and the per-chunk pairs differ.
    cfg = MICRO.resolved()
    runs = {}
    for sign in ("positive", "both"):
        for objective in train.OBJECTIVES:
            wam, wm = micro_models(cfg)
            wam.freeze_video()
            opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
            row, _ = train.rl_iteration(replace(cfg, objective=objective, adv_sign=sign), wam, wm, micro_resets(),
                                        opt, 0)
            runs[sign, objective] = (row["objective"], [p.detach().clone() for p in wam.action_parameters()])
    for clipped, aspo in (("probes", "fpo++"), ("fpo", "spo")):  # the same ratios, the two surrogates
        (ja, pa), (jb, pb) = runs["positive", clipped], runs["positive", aspo]
        assert ja == pytest.approx(jb, rel=1e-6) and all(torch.allclose(x, y, atol=1e-7) for x, y in zip(pa, pb))
        assert runs["both", clipped][0] != pytest.approx(runs["both", aspo][0], rel=1e-4)
    assert runs["both", "probes"][0] != pytest.approx(runs["both", "fpo"][0], rel=1e-4)  # the same surrogate


def test_demo_anchor_pulls_the_action_head_toward_the_demonstrations():
    # With a large weight the anchor outweighs FPO: the action term of SFT's loss on the demonstrations
    # falls over one iteration; at weight 0 the demonstrations change nothing, bit for bit.
    cfg = MICRO.resolved()
    demo_eps = [fake_episode(12, s) for s in range(3)]
    demos = rollout.Chunks(demo_eps, cfg.wam_config(), cfg.wm_config())

    def demo_loss(wam):
        with torch.no_grad():
            batch = demos.wam_batch(np.arange(len(demos)), wam.video_times())
            return wam.sft_loss(batch, torch.Generator().manual_seed(5), video=False).item()

    runs = {}
    for lam, given in ((0.0, None), (0.0, demos), (100.0, demos)):
        wam, wm = micro_models(cfg)
        wam.freeze_video()
        before = demo_loss(wam)
        opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
        row, _ = train.rl_iteration(replace(cfg, lam_demo=lam), wam, wm, micro_resets(), opt, 0, demos=given)
        runs[lam, given is None] = (row, [p.detach().clone() for p in wam.action_parameters()], before, demo_loss(wam))
    (a, pa, _, _), (b, pb, _, _) = runs[0.0, True], runs[0.0, False]
    assert "demo_loss" not in a and all(torch.equal(x, y) for x, y in zip(pa, pb))
    row, _, before, after = runs[100.0, False]
    assert np.isfinite(row["demo_loss"]) and after < 0.8 * before


def test_demo_anchor_without_demonstrations_is_refused_before_any_work(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path), lam_demo=1.0).resolved()
    wam, wm = micro_models(cfg)
    with pytest.raises(ValueError, match="lam-demo"):
        train.rl_stage(cfg, wam, wm, micro_resets(), train.Log(cfg.out), resume=False)
    assert not os.path.exists(os.path.join(cfg.out, "rl.pt"))


def test_a_critic_of_itself_leaves_the_update_unchanged(tmp_path):
    cfg = MICRO.resolved()
    results = []
    for critics in ((), "self", "other"):
        wam, wm = micro_models(cfg)
        wam.freeze_video()
        opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
        other = copy.deepcopy(wm)
        with torch.no_grad():
            for p in other.parameters():
                p.add_(0.01)
        crit = {(): (), "self": (wm,), "other": (other,)}[critics]
        row, roll = train.rl_iteration(cfg, wam, wm, micro_resets(), opt, 0, critics=crit)
        results.append((row, roll, [p.detach().clone() for p in wam.action_parameters()]))
    (a, ra, pa), (b, rb, pb), (c, rc, pc) = results
    assert "disagreement" not in a and b["disagreement"] == 0.0 and c["disagreement"] > 0
    assert torch.equal(ra.rewards, rb.rewards) and all(torch.equal(x, y) for x, y in zip(pa, pb))
    assert torch.allclose(rc.rewards, ra.rewards - cfg.lam_unc * rc.disagreement)


def test_a_critic_of_another_layout_is_refused_before_any_work(tmp_path):
    cfg = MICRO.resolved()
    for name, change in (("ok", {}), ("flow", {"generative": True}), ("cams", {"cameras": ("front", "wrist")}),
                         ("frames", {"frames": 4})):
        wm = ActionConditionedWorldModel(replace(cfg.wm_config(), **change))
        train.save_model(str(tmp_path / name), wm)
        critic = replace(MICRO, critic=f"{tmp_path / 'ok'},{tmp_path / name}")  # comma-separated critics
        if name == "ok":
            assert critic.resolved().critics == [str(tmp_path / "ok")] * 2
        else:
            with pytest.raises(train.RunError, match=f"--critic must be a regression world model with this run's.*{name}'"):
                critic.resolved()


def test_micro_pipeline_writes_its_files(tmp_path, capsys):
    summary = train.main(["--task", "laptop"] + sum(
        ([f"--{f.name.replace('_', '-')}", str(getattr(MICRO, f.name))] for f in fields(train.Config)
         if f.name not in ("task", "out") and getattr(MICRO, f.name) != f.default), []) + ["--out", str(tmp_path),
                                                                                             "--device", "cpu"])
    for name in ("demos.npz", "play.npz", "sft.pt", "world_model.pt", "rl.pt", "metrics.jsonl", "summary.json",
                 "stages.json"):
        assert (tmp_path / name).exists(), name
    assert set(summary["eval"]) == {"sft", "rl"} and summary["eval"]["rl"]["episodes"] == 1
    out = capsys.readouterr().out
    assert "policy" in out and "wall time" in out
    res = train.main(["eval", "--checkpoint", str(tmp_path / "rl.pt"), "--eval-episodes", "1", "--unipc-steps", "2",
                      "--device", "cpu"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(res))
    assert res["sampling_seed"] == summary["eval"]["rl"]["sampling_seed"] == MICRO.seed  # as the run's own evaluation
    assert {"success_rate", "successes", "episodes", "mean_time_s", "mean_control_steps"} <= set(res)
    assert len(res["successful_seeds"]) == res["successes"] and set(res["successful_seeds"]) <= {train.EVAL_SEED}


def test_help_lists_every_flag(capsys):
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = capsys.readouterr().out
    for f in fields(train.Config):
        assert f"--{f.name.replace('_', '-')}" in text
    assert "--tiny" in text and "--resume" in text


def test_the_former_world_model_defaults_first_give_a_former_run_and_later_flags_win():
    # the README's way to rerun a command made before the U-Net became the default world model
    former = sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in train.FORMER_DEFAULTS.items()), [])
    parse = lambda argv: train.config_from(train.config_parser("t", "").parse_args(former + argv))  # noqa: E731
    assert all(getattr(parse([]), k) == v for k, v in train.FORMER_DEFAULTS.items())
    assert parse(["--wm-arch", "unet", "--wm-steps", "2500"]).wm_arch == "unet"
    assert parse(["--wm-steps", "2500"]).wm_steps == 2500
    assert train.stage_key(parse([]), "world_model") == train.stage_key(train.Config(**train.recorded({})), "world_model")


def test_bad_flags_are_clear_errors(capsys):
    with pytest.raises(SystemExit):
        train.main(["--task", "towel"])
    assert "task must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["eval", "--checkpoint", "/nonexistent.pt"])
    assert "no such file" in capsys.readouterr().err


def test_an_unrolled_world_model_is_chosen_on_its_unrolled_loss_and_kept_apart(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path), wm_unroll=2).resolved()
    eps = [fake_episode(20, s) for s in range(5)]
    model = train.train_world_model(cfg, eps[:4], eps[4:], train.Log(cfg.out))
    va, rng = rollout.Chunks(eps[4:], cfg.wam_config(), model.config), np.random.default_rng(0)
    val_idx = [rng.integers(0, len(va), cfg.wm_batch) for _ in range(8)]  # fit's fixed validation batches
    with torch.no_grad():
        unrolled = np.mean([model.rollout_loss([va.wm_batch(i, model.config, k * 8) for k in range(2)]).item()
                            for i in val_idx])
        one_call = np.mean([model.loss(va.wm_batch(i, model.config)).item() for i in val_idx])
    saved = train.read_checkpoint(str(tmp_path / "world_model.pt"), ActionConditionedWorldModel)["val_loss"]
    assert saved == pytest.approx(unrolled, rel=1e-5) and abs(saved - one_call) > 1e-3
    assert train.stage_key(cfg, "rl")["wm_unroll"] == 2  # never reused for a run that asks for 1
    with pytest.raises(ValueError, match="--wm-unroll must be 1 with --wm-sample-steps"):
        replace(MICRO, wm_unroll=2, wm_sample_steps=2).resolved()
    with pytest.raises(ValueError, match="--wm-change-std must be 0 without --wm-sample-steps"):
        replace(MICRO, wm_change_std=0.12).resolved()
    for other in ({}, {"wm_sample_steps": 2, "world_model": "sim"}):  # nothing to share: refused before any work
        with pytest.raises(ValueError, match="--wm-noise must be member without a learned generative world model"):
            replace(MICRO, wm_noise="group", **other).resolved()
        with pytest.raises(ValueError, match="--wm-samples must be 1 without a learned generative world model"):
            replace(MICRO, wm_samples=2, **other).resolved()


class _Scalar(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w, self.config = torch.nn.Parameter(torch.tensor([3.0])), train.Config()  # save_model keeps a config


def test_an_averaged_model_is_validated_and_kept_while_training_goes_on_with_its_own_weights(tmp_path):
    model, d, steps, seen, checked = _Scalar(), 0.5, 6, [], []
    def train_loss(idx, g):
        seen.append(model.w.item())  # the weights of steps 1..k-1, k = the call
        return (model.w - 1.0).pow(2).sum()
    def val_loss(idx, g):
        checked.append(model.w.item())
        return (model.w - 1.0).pow(2).sum()
    train.fit("m", model, train_loss, val_loss, 8, 8, steps, 2, 0.1, steps, str(tmp_path / "m.pt"), 0,
              train.Log(str(tmp_path)), ema=d)
    trained = seen[1:] + [model.w.item()]  # the weights after each step; the last stay in the model
    avg = seen[0]
    for k, w in enumerate(trained, 1):
        avg += (w - avg) * (1 - min(d, (1 + k) / (10 + k)))
    assert checked[:8] == [trained[-1]] * 8 and checked[8:] == pytest.approx([avg] * 8)  # trained, then average
    kept = torch.load(tmp_path / "m.pt", weights_only=True)
    assert kept["state_dict"]["w"].item() == pytest.approx(avg) and avg != pytest.approx(trained[-1])
    assert torch.load(tmp_path / "m_trained.pt", weights_only=True)["state_dict"]["w"].item() == trained[-1]
    row = json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])
    assert row["val_loss"] == pytest.approx((avg - 1) ** 2) and row["val_loss_raw"] == pytest.approx((trained[-1] - 1) ** 2)


def test_wilson_interval():
    lo, hi = train.wilson(11, 50)
    assert lo == pytest.approx(0.1275, abs=1e-3) and hi == pytest.approx(0.3524, abs=1e-3)
    assert train.wilson(0, 10)[0] == 0.0 and train.wilson(10, 10)[1] == 1.0


def test_action_only_baseline_has_no_video_stream(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path)).resolved()
    eps = [fake_episode(12, s) for s in range(5)]
    model = train.train_wam(cfg, eps[:4], eps[4:], train.Log(cfg.out), video=False)
    assert model.n_fut == 0 and model.video_times() == [] and (tmp_path / "action_only.pt").exists()
    assert not (tmp_path / "action_only_step1.pt").exists()


# ---- checkpoints --------------------------------------------------------------------------------


def test_wam_save_load_round_trip(tmp_path):
    import test_wam

    model = test_wam.tiny()
    model.set_action_stats(torch.randn(50, 7))
    path = str(tmp_path / "wam.pt")
    train.save_model(path, model, step=7)
    loaded = train.load_model(path, WorldActionModel)
    assert loaded.config == model.config
    assert torch.equal(loaded.action_mean, model.action_mean) and torch.equal(loaded.action_std, model.action_std)
    z, tau, cond = test_wam.inputs(model)
    assert torch.equal(loaded.velocity(z, tau, cond), model.velocity(z, tau, cond))
    assert torch.load(path, weights_only=True)["step"] == 7
    torch.save({"nothing": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="checkpoint"):
        train.load_model(str(tmp_path / "bad.pt"), WorldActionModel)


def test_world_model_pose_stats_and_save_load(tmp_path):
    import test_world_model

    model = test_world_model.trained_a_little()
    model.set_pose_stats(torch.randn(100, 7) * 0.1 + torch.tensor([0.4, 0.1, 0.3, 0, 0, 0, 0]))
    train.save_model(str(tmp_path / "wm.pt"), model)
    loaded = train.load_model(str(tmp_path / "wm.pt"), ActionConditionedWorldModel).freeze()
    assert loaded.config == model.config and torch.equal(loaded.pos_mean, model.pos_mean)
    frames, ph, pf = test_world_model.inputs()
    assert torch.equal(loaded.predict(frames, ph, pf), model.freeze().predict(frames, ph, pf))


def test_broken_or_foreign_checkpoints_are_named(tmp_path):
    wam, wm = micro_models(MICRO)
    good, policy = str(tmp_path / "wm.pt"), str(tmp_path / "sft.pt")
    train.save_model(good, wm)
    train.save_model(policy, wam)
    data = open(good, "rb").read()
    for name, content in (("empty.pt", b""), ("half.pt", data[: len(data) // 2]),
                          ("random.pt", np.random.default_rng(0).bytes(4096))):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=f"{name} is not a readable checkpoint.*expected a policy"):
            train.load_model(str(tmp_path / name), WorldActionModel)
    with pytest.raises(ValueError, match="wm.pt holds a ActionConditionedWorldModel, expected a policy"):
        train.load_model(good, WorldActionModel)
    with pytest.raises(ValueError, match="sft.pt holds a WorldActionModel, expected a world model"):
        train.load_model(policy, ActionConditionedWorldModel)
    with pytest.raises(SystemExit):
        train.main(["eval", "--checkpoint", good])


# ---- runs that cannot lie -----------------------------------------------------------------------


def rl_rows(run) -> list:
    """The RL rows of a run's metrics.jsonl, without their timings (which differ between runs)."""
    return [{k: v for k, v in json.loads(line).items() if k not in ("rollout_s", "update_s")}
            for line in open(run / "metrics.jsonl") if '"stage": "rl"' in line]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished")
    train.run(replace(MICRO, out=str(out)))
    return out


def test_resume_refuses_files_of_other_settings_before_touching_anything(finished):
    before = {f: (finished / f).read_bytes() for f in ("config.json", "metrics.jsonl", "stages.json")}
    with pytest.raises(ValueError, match=r"demos.npz was made with --task 'laptop'.*asks for 'duck'"):
        train.run(replace(MICRO, out=str(finished), task="duck", seed=7), resume=True)
    with pytest.raises(ValueError, match=r"sft.pt was made with --seed 0.*asks for 7"):
        train.run(replace(MICRO, out=str(finished), seed=7), resume=True)
    with pytest.raises(ValueError, match=r"rl.pt was made with --rl-lr 0.001"):
        train.run(replace(MICRO, out=str(finished), rl_lr=1e-4), resume=True)
    with pytest.raises(ValueError, match="holds 2 RL iterations, more than --iterations 1"):
        train.run(replace(MICRO, out=str(finished), iterations=1), resume=True)
    assert {f: (finished / f).read_bytes() for f in before} == before


def test_fresh_run_refuses_a_run_directory_unless_overwritten(finished, tmp_path, capsys):
    with pytest.raises(ValueError, match="already holds a run"):
        train.run(replace(MICRO, out=str(finished)))
    with pytest.raises(SystemExit):
        train.main(["--tiny", "--out", str(finished)])
    assert "--overwrite replaces it" in capsys.readouterr().err
    out = tmp_path / "again"
    shutil.copytree(finished, out)
    (out / "notes.txt").write_text("mine")
    train.run(replace(MICRO, out=str(out), iterations=1), overwrite=True)
    rows = [r for r in map(json.loads, open(out / "metrics.jsonl")) if r["stage"] == "rl"]
    assert [r["iteration"] for r in rows] == [1]  # nothing of the old run is left to be reused
    assert (out / "notes.txt").read_text() == "mine"  # files that are not the run's are left alone


def test_init_from_shares_only_the_stages_that_match(finished, tmp_path):
    out = tmp_path / "lr"
    train.run(replace(MICRO, out=str(out), rl_lr=1e-2), init_from=str(finished))
    for name in ("demos.npz", "play.npz", "sft.pt", "world_model.pt"):
        assert os.stat(out / name).st_ino == os.stat(finished / name).st_ino, name
    assert os.stat(out / "rl.pt").st_ino != os.stat(finished / "rl.pt").st_ino
    assert json.load(open(out / "stages.json"))["rl"]["rl_lr"] == 1e-2


def test_an_averaged_world_model_keeps_its_trained_weights_beside_it_linked_and_replaced_with_it(finished, tmp_path):
    ema, linked = tmp_path / "ema", tmp_path / "linked"
    train.run(replace(MICRO, out=str(ema), wm_ema=0.5, iterations=1), init_from=str(finished))
    assert os.stat(ema / "world_model.pt").st_ino != os.stat(finished / "world_model.pt").st_ino  # keyed apart
    trained = train.read_checkpoint(str(ema / "world_model_trained.pt"), ActionConditionedWorldModel)
    averaged = train.read_checkpoint(str(ema / "world_model.pt"), ActionConditionedWorldModel)
    assert any(not torch.equal(trained["state_dict"][k], v) for k, v in averaged["state_dict"].items())
    train.run(replace(MICRO, out=str(linked), wm_ema=0.5, iterations=1), init_from=str(ema))
    assert os.stat(linked / "world_model_trained.pt").st_ino == os.stat(ema / "world_model_trained.pt").st_ino
    train.run(replace(MICRO, out=str(linked), iterations=1), overwrite=True)
    assert not (linked / "world_model_trained.pt").exists()  # not left to pass for the new run's


def test_a_world_model_with_a_longer_history_is_keyed_apart_and_carries_rl(finished, tmp_path):
    out = tmp_path / "h2"
    train.run(replace(MICRO, out=str(out), wm_history=2, iterations=1), init_from=str(finished))
    assert os.stat(out / "world_model.pt").st_ino != os.stat(finished / "world_model.pt").st_ino
    assert os.stat(out / "sft.pt").st_ino == os.stat(finished / "sft.pt").st_ino
    wm = train.read_checkpoint(str(out / "world_model.pt"), ActionConditionedWorldModel)
    assert wm["config"]["history_frames"] == 2
    assert train.read_checkpoint(str(out / "rl.pt"), WorldActionModel)["iteration"] == 1


def test_init_from_several_directories_takes_each_stage_from_the_first_that_matches(finished, tmp_path, capsys):
    other, copy, out = tmp_path / "wm1", tmp_path / "copy", tmp_path / "both"
    train.run(replace(MICRO, out=str(other), wm_seed=1, iterations=1), init_from=str(finished))
    shutil.copytree(finished, copy)  # the same records in files of their own
    train.run(replace(MICRO, out=str(out), wm_seed=1), init_from=f"{copy},{finished},{other}")
    for name in ("demos.npz", "play.npz", "sft.pt", "sft_step2.pt"):
        assert os.stat(out / name).st_ino == os.stat(copy / name).st_ino, name  # the first directory's
    assert os.stat(out / "world_model.pt").st_ino == os.stat(other / "world_model.pt").st_ino  # the only match
    assert os.stat(out / "rl.pt").st_ino not in {os.stat(d / "rl.pt").st_ino for d in (finished, copy, other)}
    with pytest.raises(SystemExit):
        train.main(["--tiny", "--out", str(tmp_path / "x"), "--init-from", f"{finished},{tmp_path / 'nope'}"])
    assert f"--init-from '{tmp_path / 'nope'}': not a run directory" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_rl_seed_and_advantage_settings_redo_only_rl(finished, tmp_path):
    changes = (("rl_seed", {"rl_seed": 1}), ("batch", {"adv_scale": "batch"}), ("pos", {"adv_sign": "positive"}),
               ("kl", {"target_kl": 1e-12}), ("fpp", {"objective": "fpo++"}))
    for name, change in changes:
        out = tmp_path / name
        train.run(replace(MICRO, out=str(out), **change), init_from=str(finished))
        for f in ("sft.pt", "world_model.pt"):
            assert os.stat(out / f).st_ino == os.stat(finished / f).st_ino, (name, f)
        assert os.stat(out / "rl.pt").st_ino != os.stat(finished / "rl.pt").st_ino, name
    first, other, batch = rl_rows(finished)[0], rl_rows(tmp_path / "rl_seed")[0], rl_rows(tmp_path / "batch")[0]
    assert other["reward"] != first["reward"]  # other resets or noise
    assert batch["reward"] == first["reward"] and batch["adv_std"] != first["adv_std"]  # same rollout, other scale
    pos = rl_rows(tmp_path / "pos")[0]
    assert pos["reward"] == first["reward"] and pos["adv_mean"] > 0.1 > abs(first["adv_mean"])  # the negatives gone
    kl = rl_rows(tmp_path / "kl")[0]
    assert kl["reward"] == first["reward"] and kl["fpo_steps"] == 1 < first["fpo_steps"]  # same rollout, one step
    fpp = rl_rows(tmp_path / "fpp")[0]
    assert fpp["reward"] == first["reward"] and fpp["objective"] != first["objective"]  # same rollout, other update
    assert fpp["loss_old"] == pytest.approx(first["loss_old"], rel=1e-5)  # the mean of the per-probe losses


def test_linear_lr_schedule_decays_to_zero_at_the_last_iteration_and_keys_the_iterations(finished, tmp_path):
    assert [r["lr"] for r in rl_rows(finished)] == [MICRO.rl_lr] * 2  # constant
    cfg = replace(MICRO, out=str(tmp_path / "lin"), iterations=4, rl_lr_schedule="linear")
    train.run(cfg, init_from=str(finished))
    rows = rl_rows(tmp_path / "lin")
    assert [r["lr"] for r in rows] == pytest.approx([1e-3, 7.5e-4, 5e-4, 2.5e-4])
    assert rows[0]["reward"] == rl_rows(finished)[0]["reward"]  # iteration 1 is the constant run's
    key = lambda **kw: train.stage_key(replace(MICRO, **kw), "rl")  # noqa: E731
    assert key(iterations=3) == key() and key(iterations=3, rl_lr_schedule="linear") != key(rl_lr_schedule="linear")
    with pytest.raises(train.RunError, match="--iterations 4"):  # a longer run would not repeat this one's schedule
        train.run(replace(cfg, iterations=6), resume=True)


def test_stop_cfm_growth_keeps_the_policy_before_the_iteration_past_it_and_resume_keeps_it_stopped(finished, tmp_path):
    l1, l2 = (r["loss_old"] for r in rl_rows(finished))
    assert l2 > l1  # the micro run's loss grows, so a factor between 1 and l2 / l1 stops it at iteration 2
    cfg = replace(MICRO, out=str(tmp_path / "stop"), stop_cfm_growth=(1 + l2 / l1) / 2)
    train.run(cfg, init_from=str(finished))
    rows = rl_rows(tmp_path / "stop")
    assert [r["iteration"] for r in rows] == [1, 2] and rows[1]["stopped"] and rows[1]["fpo_steps"] == 0
    assert rows[1]["loss_old"] == pytest.approx(l2, rel=1e-5)  # the same rollout as the run without the rule
    ckpt = torch.load(tmp_path / "stop" / "rl.pt", weights_only=True)
    assert ckpt["iteration"] == 1 and ckpt["stopped"]
    train.run(replace(MICRO, out=str(tmp_path / "one"), iterations=1), init_from=str(finished))
    one = torch.load(tmp_path / "one" / "rl.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(one[k], v) for k, v in ckpt["state_dict"].items())  # iteration 1's policy
    before = (tmp_path / "stop" / "rl.pt").read_bytes()
    train.run(replace(cfg, iterations=4), resume=True)
    assert len(rl_rows(tmp_path / "stop")) == 2 and (tmp_path / "stop" / "rl.pt").read_bytes() == before


def test_rl_with_the_simulator_is_keyed_without_the_learned_world_model():
    key = lambda **kw: train.stage_key(replace(MICRO, **kw), "rl")  # noqa: E731
    assert key(wm_arch="unet") != key() and key(policy_episodes=4) != key()
    sim = key(world_model="sim")
    assert sim == key(world_model="sim", wm_arch="unet", wm_steps=7, play_episodes=3, policy_episodes=4)
    assert sim != key(world_model="sim", seed=1) and "sft_steps" in sim and "play_episodes" not in sim


def test_critics_are_comma_separated_and_their_weight_is_keyed_only_with_one(finished, tmp_path):
    key = lambda **kw: train.stage_key(replace(MICRO, **kw), "rl")  # noqa: E731
    assert key(lam_unc=5.0) == key() and key(critic="c.pt", lam_unc=5.0) != key(critic="c.pt")
    out = tmp_path / "lam"
    train.run(replace(MICRO, out=str(out), lam_unc=5.0), init_from=str(finished))
    assert os.stat(out / "rl.pt").st_ino == os.stat(finished / "rl.pt").st_ino
    both, wm = tmp_path / "two", str(finished / "world_model.pt")  # W itself, twice, as critics: no disagreement
    train.run(replace(MICRO, out=str(both), critic=f"{wm},{wm}"), init_from=str(finished))
    assert [r["disagreement"] for r in map(json.loads, open(both / "metrics.jsonl")) if r["stage"] == "rl"] == [0.0] * 2


def test_init_from_a_longer_rl_run_replays_its_first_iterations(finished, tmp_path):
    out = tmp_path / "short"
    train.run(replace(MICRO, out=str(out), iterations=1), init_from=str(finished))
    assert os.stat(out / "sft.pt").st_ino == os.stat(finished / "sft.pt").st_ino
    assert os.stat(out / "rl.pt").st_ino != os.stat(finished / "rl.pt").st_ino

    assert rl_rows(out) == rl_rows(finished)[:1]


def test_a_torn_metrics_line_is_completed_and_skipped(tmp_path, capsys):
    log = train.Log(str(tmp_path))
    log("rl", iteration=1)
    with open(log.path, "a") as f:
        f.write('{"stage": "rl", "itera')  # killed while appending
    log("rl", iteration=2)
    assert [r["iteration"] for r in train.read_metrics(log.path, "rl")] == [1, 2]
    assert "skipped 1 torn line" in capsys.readouterr().err


def test_init_from_a_shorter_constant_rl_run_continues_it_and_logs_its_whole_curve(finished, tmp_path):
    out = tmp_path / "long"
    train.run(replace(MICRO, out=str(out), iterations=3), init_from=str(finished))
    assert os.stat(out / "sft.pt").st_ino == os.stat(finished / "sft.pt").st_ino
    rows = rl_rows(out)
    assert [r["iteration"] for r in rows] == [1, 2, 3] and rows[:2] == rl_rows(finished)
    assert torch.load(out / "rl.pt", weights_only=True)["iteration"] == 3
    assert torch.load(finished / "rl.pt", weights_only=True)["iteration"] == 2  # the source is left as it was


def test_a_setting_recorded_before_it_existed_reads_as_its_value_then(finished, tmp_path):
    out = tmp_path / "old"
    shutil.copytree(finished, out)
    made = json.load(open(out / "stages.json"))
    # As a run made before --wm-arch existed recorded its stages (a patch model, though the default
    # is now a U-Net):
    assert [stage for stage, key in made.items() if key.pop("wm_arch", None)] == ["world_model", "rl"]
    assert train.Config().wm_arch != "patch"
    (out / "stages.json").write_text(json.dumps(made))
    before = (out / "world_model.pt").read_bytes()
    train.run(replace(MICRO, out=str(out)), resume=True)
    assert (out / "world_model.pt").read_bytes() == before  # reused, not retrained
    with pytest.raises(ValueError, match=r"world_model.pt was made with --wm-arch 'patch'; this run asks for 'unet'"):
        train.run(replace(MICRO, out=str(out), wm_arch="unet"), resume=True)


def test_a_broken_episode_file_is_named_on_resume(finished, tmp_path):
    out = tmp_path / "broken"
    shutil.copytree(finished, out)
    data = (out / "play.npz").read_bytes()
    (out / "play.npz").write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"play.npz.*Delete .*play.npz and rerun with --resume"):
        train.run(replace(MICRO, out=str(out)), resume=True)


BAD_FLAGS = [("--iterations", "-1"), ("--groups", "0"), ("--sft-steps", "0"), ("--val-every", "0"),
             ("--group-size", "1"), ("--chunks", "0"), ("--probes", "0"), ("--unipc-steps", "0"), ("--epochs", "0"),
             ("--minibatch", "0"), ("--eval-episodes", "0"), ("--clip-eps", "1.0"), ("--gamma", "1.5"),
             ("--rl-lr", "nan"), ("--demos", "3"), ("--cameras", "front,top"), ("--device", "tpu"),
             ("--reward", "both"), ("--lam-goal", "-1"), ("--wam-width", "30"), ("--critic", "/nonexistent.pt"),
             ("--lam-unc", "-1"), ("--rl-seed", "-1"), ("--adv-scale", "chunk"), ("--objective", "ppo"),
             ("--adv-sign", "negative"), ("--target-kl", "-1"), ("--stop-cfm-growth", "0.5"),
             ("--wm-ema", "1.0"), ("--wm-change-weight", "-1")]


@pytest.mark.parametrize("flag,value", BAD_FLAGS)
def test_every_flag_is_checked_before_any_work(tmp_path, capsys, flag, value):
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        train.main(["--tiny", "--out", str(out), flag, value])
    err = capsys.readouterr().err
    assert f"{flag} must be" in err or (flag == "--wam-width" and "--wam-width" in err and "multiple" in err), err
    assert not out.exists()


def test_the_default_coordinates_ask_the_patch_transformer_for_an_explicit_0(tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        train.main(["--tiny", "--out", str(out), "--wm-arch", "patch"])
    assert "--wm-coords must be 0 with --wm-arch patch" in capsys.readouterr().err and not out.exists()
    assert not train.config_from(train.config_parser("t", "").parse_args(["--wm-arch", "patch", "--wm-coords", "0"]))\
        .wm_config().coords


def test_eval_flags_are_checked(finished, capsys):
    for flag, value in (("--eval-episodes", "0"), ("--unipc-steps", "0"), ("--shift", "0"), ("--eval-first-seed", "-1")):
        with pytest.raises(SystemExit):
            train.main(["eval", "--checkpoint", str(finished / "rl.pt"), flag, value])
        assert f"{flag} must be" in capsys.readouterr().err


def test_a_model_goal_needs_a_learned_world_model():
    with pytest.raises(ValueError, match="--goal-image must be frame with --world-model sim"):
        train.Config(goal_image="model", world_model="sim").resolved()


def test_device_auto_and_missing_cuda():
    assert train.Config(device="auto").resolved().device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert train.Config(device="cpu").resolved().device == "cpu"
    for name in ("tpu", "gpu") + (() if torch.cuda.is_available() else ("cuda",)):
        with pytest.raises(ValueError, match="--device must be auto, cpu, or cuda / cuda:N where torch sees"):
            train.Config(device=name).resolved()


def test_nan_stops_rl_before_anything_is_saved(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path)).resolved()
    wam, wm = micro_models(cfg)
    broken = ActionConditionedWorldModel(wm.config)
    broken.load_state_dict(wm.state_dict())
    with torch.no_grad():
        broken.out.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        train.rl_stage(cfg, wam, broken.freeze(), micro_resets(), train.Log(cfg.out), resume=False)
    assert not (tmp_path / "rl.pt").exists()
    # A NaN gradient stops the update before the optimiser steps on it.
    wam.freeze_video()
    head = [p.detach().clone() for p in wam.action_parameters()]
    wam.action_parameters()[0].register_hook(lambda grad: grad * float("nan"))
    opt = torch.optim.AdamW(wam.action_parameters(), lr=1e-3)
    with pytest.raises(FloatingPointError, match="gradient norm nan"):
        train.rl_iteration(cfg, wam, wm, micro_resets(), opt, 0)
    assert all(torch.equal(a, b) for a, b in zip(head, wam.action_parameters()))


def test_rl_with_the_simulator_as_world_model_logs_true_success(tmp_path):
    train.run(replace(MICRO, out=str(tmp_path), world_model="sim"))
    rows = [r for r in map(json.loads, open(tmp_path / "metrics.jsonl")) if r["stage"] == "rl"]
    assert [r["iteration"] for r in rows] == [1, 2] and all(0 <= r["sim_success"] <= 1 for r in rows)
    assert not (tmp_path / "world_model.pt").exists() and not (tmp_path / "play.npz").exists()


def test_the_sft_policy_executions_join_the_world_model_data(tmp_path):
    train.run(replace(MICRO, out=str(tmp_path), policy_episodes=5, wm_sample_steps=2, wm_patch=4))
    episodes = ur5.load_episodes(str(tmp_path / "policy.npz"))
    assert len(episodes) == 5 and [e["seed"] for e in episodes] == list(range(train.POLICY_SEED, train.POLICY_SEED + 5))
    assert all(len(e["actions"]) == ur5.CHUNK * 10 for e in episodes)  # the whole time limit, not stopped at success
    stages = json.load(open(tmp_path / "stages.json"))
    assert stages["world_model"]["seed"] == MICRO.seed and stages["world_model"]["policy_episodes"] == 5
    wm = train.load_model(str(tmp_path / "world_model.pt"), ActionConditionedWorldModel)
    assert wm.config.generative and wm.config.sample_steps == 2 and wm.config.patch == 4


def test_a_generative_world_model_is_reused_at_other_sampling_steps_and_so_are_older_records(tmp_path):
    first, one = tmp_path / "k2", tmp_path / "k1"  # a step size at which two steps make the noise matter
    cfg = replace(MICRO, out=str(first), wm_sample_steps=2, wm_patch=4, iterations=1, wm_lr=0.05)
    train.run(cfg)
    made, inode = json.load(open(first / "stages.json")), os.stat(first / "world_model.pt").st_ino
    for stage in ("world_model", "rl"):  # as a run recorded them when the steps were the world model's own
        made[stage]["wm_sample_steps"] = 2 if made[stage].pop("wm_generative") else 0
    (first / "stages.json").write_text(json.dumps(made))
    train.run(cfg, resume=True)
    train.run(replace(cfg, out=str(one), wm_sample_steps=1), init_from=str(first))
    assert os.stat(one / "world_model.pt").st_ino == os.stat(first / "world_model.pt").st_ino == inode  # not retrained
    assert rl_rows(one)[0]["reward"] != rl_rows(first)[0]["reward"]  # RL sampled it in one step
    shared = tmp_path / "shared"  # --wm-noise is RL's too: the same file, other rewards
    train.run(replace(cfg, out=str(shared), wm_sample_steps=1, wm_noise="group"), init_from=str(one))
    assert os.stat(shared / "world_model.pt").st_ino == inode and rl_rows(shared)[0]["reward"] != rl_rows(one)[0]["reward"]
    assert json.load(open(shared / "stages.json"))["rl"]["wm_noise"] == "group"
    averaged = tmp_path / "averaged"  # and so is --wm-samples
    train.run(replace(cfg, out=str(averaged), wm_sample_steps=1, wm_samples=2), init_from=str(one))
    assert os.stat(averaged / "world_model.pt").st_ino == inode
    assert rl_rows(averaged)[0]["reward"] != rl_rows(one)[0]["reward"]
    assert json.load(open(averaged / "stages.json"))["rl"]["wm_samples"] == 2
    wm = train.load_world_model(replace(cfg, wm_sample_steps=1).resolved(), str(one / "world_model.pt"))
    assert wm.config.sample_steps == 1
    with pytest.raises(ValueError, match=r"was made with --wm-sample-steps > 0: True; this run asks for False"):
        train.run(replace(cfg, wm_sample_steps=0, iterations=2), resume=True)


def test_goal_images_from_the_world_models_own_prediction(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(train.rollout, "model_goals", lambda *a, **k: seen.append(a) or [np.full_like(
        e["images"][0], 9) for e in a[1]])
    train.run(replace(MICRO, out=str(tmp_path), goal_image="model"))
    assert len(seen) == 1 and len(seen[0][1]) == 4  # one goal per training demonstration (4:1 of 5)
    assert json.load(open(tmp_path / "stages.json"))["rl"]["goal_image"] == "model"
