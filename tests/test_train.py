import json
import os
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

import rollout
import train
import ur5
from wam import WorldActionModel
from world_model import ActionConditionedWorldModel

MICRO = replace(train.Config(), demos=5, play_episodes=5, latent_size=16, wam_width=32, wam_depth=1, head_width=32,
                head_depth=1, sft_steps=2, sft_batch=4, val_every=2, wm_width=32, wm_depth=1, wm_steps=2, wm_batch=4,
                iterations=2, groups=2, group_size=2, chunks=2, epochs=2, minibatch=3, unipc_steps=2,
                eval_episodes=1, pictures=1, rl_lr=1e-3, snapshot_every=1, classifier_steps=2)


def fake_episode(T=12, seed=0, V=len(MICRO.views)):
    """Frame t is the flat colour t; actions are joint targets near home, gripper t/T."""
    rng = np.random.default_rng(seed)
    images = np.broadcast_to(np.arange(T + 1, dtype=np.uint8)[:, None, None, None, None], (T + 1, V, 16, 16, 3)).copy()
    q = ur5.HOME + 0.01 * np.cumsum(rng.normal(size=(T, 6)), 0)
    actions = np.column_stack([q, np.arange(T) / T])
    joints = np.vstack([ur5.HOME, q])
    return {"images": images, "actions": actions, "joints": joints, "gripper": np.append(0.0, actions[:, 6]),
            "tcp": ur5.tcp_pose(joints), "instruction": "close the laptop", "success": True}


def test_chunks_index_frames_actions_and_poses():
    eps = [fake_episode(12, 0, V=2), fake_episode(9, 1, V=2)]
    data = train.Chunks(eps, size=16)
    assert len(data) == 21
    idx = np.array([0, 10, 12, 20])  # episode 0 at t = 0 and 10, episode 1 at t = 0 and 8
    b = data.wam_batch(idx, [2, 4, 6, 8])
    assert b["video"].shape == (4, 5, 2, 3, 16, 16)
    assert b["video"][:, :, 0, 0, 0, 0].tolist() == [[0, 2, 4, 6, 8], [10, 12, 12, 12, 12], [0, 2, 4, 6, 8],
                                                     [8, 9, 9, 9, 9]]
    assert torch.allclose(b["actions"][1, :2], torch.as_tensor(eps[0]["actions"][10:12], dtype=torch.float32))
    assert torch.allclose(b["actions"][1, 2:], torch.as_tensor(eps[0]["actions"][11], dtype=torch.float32).expand(6, 7))
    wm = ActionConditionedWorldModel(train.Config(latent_size=16).wm_config()).config
    w = data.wm_batch(idx, wm)
    assert w["images"][:, :, 0, 0, 0, 0].tolist() == [[0, 0], [9, 10], [0, 0], [7, 8]]
    assert w["target"][:, :, 0, 0, 0, 0].tolist()[1] == [11, 12, 12, 12, 12, 12, 12, 12]
    stream = train.pose_stream(eps[0], 10, 20)
    assert stream.shape == (25, 7)
    assert torch.allclose(w["poses_history"][1], torch.as_tensor(stream[17:21], dtype=torch.float32))
    assert torch.allclose(w["poses_future"][1, :4], torch.as_tensor(stream[21:25], dtype=torch.float32))
    assert torch.allclose(w["poses_future"][1, 4:], torch.as_tensor(stream[24], dtype=torch.float32).expand(12, 7))
    assert torch.allclose(w["poses_history"][0], torch.as_tensor(stream[0], dtype=torch.float32).expand(4, 7))


def test_pose_stream_hits_the_commanded_targets():
    ep = fake_episode()
    stream = train.pose_stream(ep, 10, 20)
    assert np.allclose(stream[0, :6], ep["tcp"][0]) and stream[0, 6] == ep["gripper"][0]
    assert np.allclose(stream[2::2, :3], ur5.forward_kinematics(ep["actions"][:, :6])[:, :3, 3], atol=1e-5)


def test_split_is_four_to_one_by_episode():
    train_eps, test_eps = train.split(list(range(10)))
    assert train_eps == [0, 1, 2, 3, 5, 6, 7, 8] and test_eps == [4, 9]


def test_psnr_table_against_the_copy_baseline():
    eps = [fake_episode(12, s) for s in range(2)]
    for ep in eps:
        ep["images"] = ep["images"] * 20  # every frame differs from the last by 20 levels: all pixels change
    wm = ActionConditionedWorldModel(train.Config(latent_size=16).wm_config())  # zero-initialised: copies the frame
    res = train.psnr_table(wm, eps, 16)
    assert res["changed_fraction"] == 1.0
    assert res["psnr_model"] == pytest.approx(res["psnr_copy_last"]) == pytest.approx(res["psnr_model_changed"])
    for ep in eps:
        ep["images"] = np.full_like(ep["images"], 7)
    res = train.psnr_table(wm, eps, 16)
    assert res["psnr_copy_last"] == float("inf") and res["psnr_model"] > 100  # float rounding of the [-1, 1] scale
    assert res["changed_fraction"] == 0 and res["psnr_model_changed"] is None


def micro_models(cfg):
    torch.manual_seed(0)
    wam = WorldActionModel(cfg.wam_config())
    wm = ActionConditionedWorldModel(cfg.wm_config())
    with torch.no_grad():
        for p in list(wam.parameters()) + list(wm.parameters()):
            p.normal_(0, 0.05)
    return wam, wm.freeze()


def micro_resets():
    return train.resets_from([fake_episode(12, s) for s in range(3)])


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
    wam.save(path, iteration=1)
    before = path.read_bytes()

    def crash(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(b"half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        wam.save(path, iteration=2)
    assert path.read_bytes() == before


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


def test_micro_pipeline_writes_its_files(tmp_path, capsys):
    summary = train.main(["--task", "laptop"] + sum(
        ([f"--{f.name.replace('_', '-')}", str(getattr(MICRO, f.name))] for f in fields(train.Config)
         if f.name not in ("task", "out") and getattr(MICRO, f.name) != f.default), []) + ["--out", str(tmp_path)])
    for name in ("demos.npz", "play.npz", "sft.pt", "world_model.pt", "rl.pt", "metrics.jsonl", "summary.json"):
        assert (tmp_path / name).exists(), name
    assert set(summary["eval"]) == {"sft", "rl"} and summary["eval"]["rl"]["episodes"] == 1
    strips = os.listdir(tmp_path / "pictures")
    assert any(s.startswith("sft_ep0_chunk0") for s in strips) and any(s.startswith("rl_ep0") for s in strips)
    out = capsys.readouterr().out
    assert "policy" in out and "wall time" in out
    res = train.main(["eval", "--checkpoint", str(tmp_path / "rl.pt"), "--episodes", "1", "--unipc-steps", "2"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(res))
    assert {"success_rate", "successes", "episodes", "mean_time_s", "mean_control_steps"} <= set(res)
    assert len(res["successful_seeds"]) == res["successes"] and set(res["successful_seeds"]) <= {train.EVAL_SEED}


def test_help_lists_every_flag(capsys):
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = capsys.readouterr().out
    for f in fields(train.Config):
        assert f"--{f.name.replace('_', '-')}" in text
    assert "--tiny" in text and "--resume" in text


def test_bad_flags_are_clear_errors(capsys):
    with pytest.raises(SystemExit):
        train.main(["--task", "towel"])
    assert "task must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["eval", "--checkpoint", "/nonexistent.pt"])
    assert "no such file" in capsys.readouterr().err


def test_wilson_interval():
    lo, hi = train.wilson(11, 50)
    assert lo == pytest.approx(0.1275, abs=1e-3) and hi == pytest.approx(0.3524, abs=1e-3)
    assert train.wilson(0, 10)[0] == 0.0 and train.wilson(10, 10)[1] == 1.0


def test_reset_states_come_from_demonstrations():
    ep = fake_episode()
    (r,) = train.resets_from([ep])
    assert isinstance(r, rollout.Reset) and np.array_equal(r.images, ep["images"][0])
    assert np.array_equal(r.goal, ep["images"][-1]) and np.allclose(r.pose[:6], ep["tcp"][0])


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("micro")
    train.run(replace(MICRO, out=str(out)))
    return str(out)


def test_q1_writes_its_curve(micro_run):
    res = train.q1(micro_run, inits=2, per_init=1, chunks=1)
    steps = [r["step"] for r in res["rows"]]
    assert steps == [1, 2] and all(0 <= r[k] <= 1 for r in res["rows"] for k in ("imagined", "consequence", "simulator"))
    saved = json.load(open(os.path.join(micro_run, "q1.json")))
    assert saved["rows"] == res["rows"] and 0 <= saved["classifier"]["accuracy"] <= 1
    assert os.path.getsize(os.path.join(micro_run, "q1.png")) > 0


def test_q3_and_q4_write_their_files(micro_run):
    res = train.q3(micro_run)
    assert set(res["curves"]) == {"combined", "traj", "goal"}
    assert all(len(rows) == MICRO.iterations and "model_success" in rows[0] for rows in res["curves"].values())
    goal_only = res["curves"]["goal"]
    assert all(r["r_traj"] != 0 for r in goal_only)  # logged, though that run's reward ignores it
    assert os.path.exists(os.path.join(micro_run, "q3.png"))
    q4 = train.q4(micro_run, groups=2, group_size=2)
    for split_name in ("train", "eval"):
        assert len(q4[split_name]["reward"]) == 4 and len(q4[split_name]["sim_success"]) == 4
    for name in ("q4.json", "q4_model.png", "q4_sim.png"):
        assert os.path.exists(os.path.join(micro_run, name))


def test_bench_reports_every_row(micro_run):
    res = train.bench(micro_run, replace(MICRO, out=micro_run))
    assert res["rollout_chunks_per_s"]["ratio"] > 0 and res["fpo_update_s"]["ratio"] > 0
    assert set(res["sampler_rms_error"]) == {"5", "10", "20"}
    assert res["sim_frames_per_s_per_view"]["ratio"] > 1 and 0 < res["sft"]["fraction_of_peak"] < 1


def test_figure_ticks_are_round_and_inside_the_range():
    assert train._ticks(1, 16) == [(5, "5"), (10, "10"), (15, "15")]
    assert [label for _, label in train._ticks(6e-17, 0.94)] == ["0", "0.2", "0.4", "0.6", "0.8"]
    assert [label for _, label in train._ticks(-10700, -5590)] == ["-10000", "-8000", "-6000"]


def test_auroc_by_hand():
    assert train.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert train.auroc([1, 1], [0, 1]) == 0.5 and np.isnan(train.auroc([1, 2], [1, 1]))


def test_action_only_baseline_has_no_video_stream(tmp_path):
    cfg = replace(MICRO, out=str(tmp_path)).resolved()
    eps = [fake_episode(12, s) for s in range(5)]
    model = train.train_wam(cfg, eps[:4], eps[4:], train.Log(cfg.out), video=False)
    assert model.n_fut == 0 and model.video_times() == [] and (tmp_path / "action_only.pt").exists()
    assert not (tmp_path / "action_only_step1.pt").exists()
