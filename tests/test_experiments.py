"""The experiments (experiments.py): Q1-Q4, world-model fidelity, gap pictures, the benchmark, figures."""
import copy
import json
import os
import shutil
from dataclasses import asdict, replace

import numpy as np
import pytest

import experiments
import rollout
import train
from test_train import MICRO, fake_episode
from wam import WAMConfig
from world_model import ActionConditionedWorldModel, WMConfig


def test_psnr_table_against_the_copy_baseline():
    eps = [fake_episode(12, s) for s in range(2)]
    for ep in eps:
        ep["images"] = ep["images"] * 20  # every frame differs from the last by 20 levels: all pixels change
    wm = ActionConditionedWorldModel(train.Config(latent_size=16).wm_config())  # zero-initialised: copies the frame
    res = experiments.psnr_table(wm, rollout.Chunks(eps, WAMConfig(), WMConfig(image_size=16)))
    assert res["changed_fraction"] == 1.0
    assert res["psnr_model"] == pytest.approx(res["psnr_copy_last"]) == pytest.approx(res["psnr_model_changed"])
    for ep in eps:
        ep["images"] = np.full_like(ep["images"], 7)
    res = experiments.psnr_table(wm, rollout.Chunks(eps, WAMConfig(), WMConfig(image_size=16)))
    assert res["psnr_copy_last"] == float("inf") and res["psnr_model"] > 100  # float rounding of the [-1, 1] scale
    assert res["changed_fraction"] == 0 and res["psnr_model_changed"] is None


def test_world_model_train_s_from_the_checkpoint_else_from_a_stage_that_trained(tmp_path):
    wm = ActionConditionedWorldModel(WMConfig(image_size=16))
    linked, trained = str(tmp_path / "linked"), str(tmp_path / "trained")
    for run in (linked, trained):  # checkpoints written before they kept their training time
        os.makedirs(run)
        train.save_model(os.path.join(run, "world_model.pt"), wm)
    train.Log(linked)("wall", name="world model", seconds=0.05)  # --init-from: the link's time, no training steps
    assert experiments.world_model_train_s(linked) is None
    log = train.Log(trained)
    log("world_model", step=250, loss=0.1, val_loss=0.1, best_val_loss=0.1, elapsed_s=9.0)
    log("wall", name="world model", seconds=12.5)
    assert experiments.world_model_train_s(trained) == 12.5  # the stage that trained it
    train.save_model(os.path.join(linked, "world_model.pt"), wm, train_s=321.0)
    assert experiments.world_model_train_s(linked) == 321.0  # the checkpoint's own record first


def test_psnr_table_reports_progress_up_to_every_clip(capsys):
    data = rollout.Chunks([fake_episode(30, s) for s in range(2)], WAMConfig(), WMConfig(image_size=16))
    wm = ActionConditionedWorldModel(train.Config(latent_size=16).wm_config())
    experiments.psnr_table(wm, data, batch=1)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "PSNR:" in ln]
    assert 1 < len(lines) <= 11 and f"{len(data)}/{len(data)} clips" in lines[-1]


def test_later_calls_feed_the_model_its_own_prediction():
    eps = [fake_episode(30, s) for s in range(2)]
    for ep in eps:
        ep["images"] = ep["images"] * 8  # each frame 8 levels above the last
    wm = ActionConditionedWorldModel(train.Config(latent_size=16).wm_config())  # copies its current frame
    res = experiments.psnr_table(wm, rollout.Chunks(eps, WAMConfig(), WMConfig(image_size=16)), calls=3)
    first, *later = [res] + res["later_calls"]
    assert len(later) == 2 and "later_calls" not in experiments.psnr_table(wm, rollout.Chunks(eps, WAMConfig(), wm.config))
    # Fed its own copies, the model holds the frame seen before the first call: the copy baseline,
    # further from the truth with every call (fed the recorded frames it would not be).
    for r in (first, *later):
        assert r["psnr_model"] == pytest.approx(r["psnr_copy_last"])
    assert first["psnr_model"] > later[0]["psnr_model"] > later[1]["psnr_model"]


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("micro")
    train.run(replace(MICRO, out=str(out)))
    return str(out)


def test_q1_writes_its_curve(micro_run):
    res = experiments.q1(micro_run, inits=2, per_init=1, chunks=1)
    steps = [r["step"] for r in res["rows"]]
    assert steps == [1, 2] and all(0 <= r[k] <= 1 for r in res["rows"] for k in ("imagined", "consequence", "simulator"))
    saved = json.load(open(os.path.join(micro_run, "q1.json")))
    assert saved["rows"] == res["rows"] and 0 <= saved["classifier"]["accuracy"] <= 1
    assert os.path.getsize(os.path.join(micro_run, "q1.png")) > 0


def test_q3_and_q4_write_their_files(micro_run):
    res = experiments.q3(micro_run)
    assert set(res["curves"]) == {"combined", "traj", "goal"}
    assert all(len(rows) == MICRO.iterations and "model_success" in rows[0] for rows in res["curves"].values())
    goal_only = res["curves"]["goal"]
    assert all(r["r_traj"] != 0 for r in goal_only)  # logged, though that run's reward ignores it
    assert os.path.exists(os.path.join(micro_run, "q3.png"))
    q4 = experiments.q4(micro_run, groups=2, group_size=2)
    for split_name in ("train", "eval"):
        assert len(q4[split_name]["reward"]) == 4 and len(q4[split_name]["sim_success"]) == 4
    for name in ("q4.json", "q4_model.png", "q4_sim.png"):
        assert os.path.exists(os.path.join(micro_run, name))


def test_fidelity_names_the_run_at_the_default_world_model_settings(micro_run, tmp_path):
    default = tmp_path / "default"  # the micro run, recorded as if made at train.py's world-model defaults
    shutil.copytree(micro_run, default)
    config = json.load(open(default / "config.json"))
    defaults = {k: v for k, v in asdict(train.Config()).items() if k.startswith(("wm_", "play", "policy"))}
    assert any(config[k] != v for k, v in defaults.items())
    train.write_json(str(default / "config.json"), {**config, **defaults})
    res = experiments.world_models([micro_run, str(default)], None, groups=1, group_size=2)
    r = res["models"][str(default)]
    top = {"default_run": str(default), "psnr_changing_db": r["psnr_model_changed"],
           "copy_psnr_changing_db": r["psnr_copy_last_changed"],
           "auroc_classifier_vs_truth": r["sft"]["auroc_classifier_vs_truth"],
           "auroc_reward_vs_truth": r["sft"]["reward"]["combined"]["auroc_within_groups"]}
    assert json.dumps({k: v for k, v in res.items() if k != "models"}) == json.dumps(top)  # NaN where no group has both
    assert "default_run" not in experiments.world_models([micro_run], None, groups=1, group_size=2)


def test_fidelity_and_gap_pictures(micro_run, tmp_path):
    res = experiments.world_models([micro_run], str(tmp_path / "wm.json"), groups=2, group_size=2,
                                   clips_from=micro_run, critic=micro_run)["models"][micro_run]
    assert res["clips"] > 0 and res["psnr_model"] > 0
    trained = train.read_checkpoint(os.path.join(micro_run, "world_model.pt"), ActionConditionedWorldModel)["train_s"]
    assert res["train_s"] == trained > 0  # the checkpoint's record, which a run linking the model shares
    keys = ("psnr_model", "psnr_copy_last", "psnr_model_changed", "psnr_copy_last_changed", "changed_fraction", "clips",
            "later_calls")
    assert len(res["later_calls"]) == MICRO.chunks - 1  # the rollout's N calls
    assert res["common_clips"] == {"run": micro_run, **{k: res[k] for k in keys}}  # the same clips: the same numbers
    assert json.load(open(os.path.join(micro_run, "fidelity.json"))) == json.loads(json.dumps(res))
    for policy in ("sft", "rl"):
        assert 0 <= res[policy]["true_success"] <= 1 and set(res[policy]["reward"]) == {"traj", "goal", "combined"}
        assert np.shape(res[policy]["classifier_prob"]) == np.shape(res[policy]["truth"]) == (2, 2)
        assert len(res[policy]["auroc_classifier_ci95"]) == len(res[policy]["auroc_reward_ci95"]) == 2
        assert np.array(res[policy]["critic"]["disagreement"]).shape == (2, 2, MICRO.chunks)
        assert res[policy]["critic"]["mean"] == 0.0  # a world model agrees with itself on the same actions
        ends = res[policy]["truth_ends"]  # one end state per rollout, b-major, agreeing with the truth
        assert [e["lid_shut"] and e["base_in_place"] for e in ends] == np.ravel(res[policy]["truth"]).tolist()
        shares = [v["share"] for k, v in res[policy]["classifier_success_by_ending"].items() if k in experiments.LAPTOP_ENDINGS]
        assert sum(shares) == pytest.approx(1.0)
    paths = experiments.gap(micro_run, "rl.pt", episodes=1)
    assert paths and all(os.path.getsize(p) > 0 and os.path.basename(p).startswith("rl_ep0_chunk") for p in paths)


def test_fidelity_refuses_a_critic_of_another_layout_before_any_work(micro_run, monkeypatch):
    cfg, wm, rest = experiments.load_run(micro_run)
    flow = copy.deepcopy(wm)
    flow.config = replace(flow.config, generative=True)
    monkeypatch.setattr(experiments, "load_run", lambda r: (cfg, wm if r == micro_run else flow, rest))
    monkeypatch.setattr(experiments, "psnr_table", lambda *a, **k: pytest.fail("PSNR measured before the critic was checked"))
    with pytest.raises(ValueError, match="cannot be .* critic"):
        experiments.fidelity(micro_run, critic="runs/flow")
    with pytest.raises(ValueError, match="draws no noise to share"):  # a regression model
        experiments.fidelity(micro_run, wm_noise="group")
    with pytest.raises(ValueError, match="draws no noise to share or to sample again"):
        experiments.fidelity(micro_run, wm_samples=2)


def test_bench_reports_every_row(micro_run):
    res = experiments.bench(micro_run, replace(MICRO, out=micro_run))
    assert res["rollout_chunks_per_s"]["ratio"] > 0 and res["fpo_update_s"]["ratio"] > 0
    assert set(res["sampler_rms_error"]) == {"5", "10", "20"}
    assert res["sim_frames_per_s_per_view"]["ratio"] > 1 and 0 < res["sft"]["fraction_of_peak"] < 1


def test_help_lists_the_experiments(capsys, tmp_path):
    with pytest.raises(SystemExit):
        experiments.main(["--help"])
    text = capsys.readouterr().out
    assert all(cmd in text for cmd in experiments.COMMANDS)
    with pytest.raises(SystemExit):
        experiments.main(["q1", "--run", "/nonexistent"])
    assert "not a run directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiments.main(["q4", "--run", ".", "--groups", "0"])
    assert "--groups must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiments.main(["q2", "--out", str(tmp_path / "q2"), "--init-from", str(tmp_path / "nope")])
    assert f"--init-from '{tmp_path / 'nope'}': not a run directory" in capsys.readouterr().err
    assert not (tmp_path / "q2").exists()  # refused before anything is written


def test_figure_ticks_are_round_and_inside_the_range():
    assert experiments._ticks(1, 16) == [(5, "5"), (10, "10"), (15, "15")]
    assert [label for _, label in experiments._ticks(6e-17, 0.94)] == ["0", "0.2", "0.4", "0.6", "0.8"]
    assert [label for _, label in experiments._ticks(-10700, -5590)] == ["-10000", "-8000", "-6000"]


def test_auroc_by_hand():
    assert experiments.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert experiments.auroc([1, 1], [0, 1]) == 0.5 and np.isnan(experiments.auroc([1, 2], [1, 1]))


def test_mcnemar_exact_by_hand():
    assert experiments.mcnemar_exact(5, 0) == 2 / 32  # all five discordant trials one way
    assert experiments.mcnemar_exact(1, 9) == experiments.mcnemar_exact(9, 1) == 2 * (1 + 10) / 1024
    assert experiments.mcnemar_exact(3, 3) == 1.0 and experiments.mcnemar_exact(0, 0) == 1.0


def _table(path, runs):
    """A gather table of runs given as (first_seed, sft outcomes, rl outcomes)."""
    train.write_json(str(path), {"runs": [{"run": f"r{i}", "eval": {
        "sft": {"first_seed": s, "outcomes": sft, "control_steps": [None] * len(sft)},
        "rl": {"first_seed": s, "outcomes": rl, "control_steps": [None] * len(rl)}}}
        for i, (s, sft, rl) in enumerate(runs)]})
    return str(path)


def test_paired_counts_trials_and_refuses_other_trials(tmp_path, capsys):
    a = _table(tmp_path / "a.json", [(7, [True, False], [True, True]), (9, [False], [False])])
    b = _table(tmp_path / "b.json", [(7, [True, False], [False, True]), (9, [False], [True])])
    res = experiments.paired(a, b)
    assert (res["both"], res["a_only"], res["b_only"], res["neither"], res["trials"]) == (1, 1, 1, 0, 3)
    assert res["mcnemar_p"] == 1.0 and res["same_sft"]
    other_sft = _table(tmp_path / "c.json", [(7, [False, False], [True, True]), (9, [False], [False])])
    assert not experiments.paired(a, other_sft)["same_sft"]
    other_trials = _table(tmp_path / "d.json", [(8, [True, False], [True, True]), (9, [False], [False])])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        experiments.main(["paired", "--a", a, "--b", other_trials])
    assert "not evaluated on the same held-out trials" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiments.main(["paired", "--a", a, "--b", _table(tmp_path / "e.json", [(7, [True], [True])])])
    assert "holds 2 runs" in capsys.readouterr().err


def test_curves_summarise_a_gathered_curve(tmp_path, capsys):
    curve = [{"iteration": i + 1, "reward": -10.0 * (3 - i), "loss_old": 0.5 + i, "sim_success": [0.1, 0.4, 0.2][i],
              "disagreement": None, "approx_kl": [1e-3, 3e-3, 2e-3][i], "clip_frac": 0.0} for i in range(3)]
    path = _table(tmp_path / "a.json", [(7, [True, False], [True, True])])
    table = json.load(open(path))
    table["runs"][0]["curve"] = curve
    train.write_json(path, table)
    (row,) = experiments.curves([path], last=2)
    assert (row["sft"], row["rl"], row["loss_old"]) == (0.5, 1.0, [0.5, 2.5])
    assert row["sim_success"] == {"peak": 0.4, "at": 2, "last": pytest.approx(0.3)}
    assert row["reward"] == [-25.0, -15.0] and row["approx_kl"] == [2e-3, 3e-3] and "disagreement" not in row
    assert "sim success peak 0.40 (2), last 0.30" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        experiments.main(["curves", "--results", str(tmp_path / "nope.json")])
    assert "no such file" in capsys.readouterr().err


def test_bootstrap_interval_resamples_states():
    truth = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 1, 0]], bool)
    assert experiments.bootstrap_ci(experiments.auroc, truth.astype(float), truth) == [1.0, 1.0]
    assert experiments.bootstrap_ci(experiments.auroc, -truth.astype(float), truth) == [0.0, 0.0]
    assert np.isnan(experiments.bootstrap_ci(experiments.auroc, np.zeros((4, 3)), np.zeros((4, 3), bool))).all()
    score = np.random.default_rng(1).random((4, 3)) + 0.3 * truth
    lo, hi = experiments.bootstrap_ci(experiments.auroc, score, truth)
    assert 0 <= lo <= experiments.auroc(score, truth) <= hi <= 1 and lo < hi
    assert experiments.bootstrap_ci(experiments.auroc, score, truth) == [lo, hi]  # seeded
    # a statistic of one state only sees resamples of that state's rows: never a mixed row
    one = experiments.bootstrap_ci(lambda s, y: float(len({tuple(r) for r in y})), score, truth)
    assert 1 <= one[0] <= one[1] <= 4


def test_reward_truth_ranks_each_term_against_the_simulator(micro_run):
    res = experiments.reward_truth(micro_run, groups=2, group_size=3, chunks=1)
    for world in ("sim", "learned", "learned_model_goal"):
        r = res[world]
        assert np.array(r["truth"]).shape == (2, 3)
        for term in ("traj", "goal", "combined"):
            assert np.array(r[term]["return"]).shape == (2, 3) and 0 <= r[term]["groups_with_both"] <= 2
            assert np.isnan(r[term]["auroc_pooled"]) or 0 <= r[term]["auroc_pooled"] <= 1


def test_laptop_endings_by_hand():
    cases = {(True, True): "success", (True, False): "shut, base moved", (False, True): "open, base in place",
             (False, False): "open, base moved"}
    assert {k: experiments.laptop_ending({"lid_shut": k[0], "base_in_place": k[1]}) for k in cases} == cases


def test_endings_repeat_the_runs_evaluation(micro_run, tmp_path):
    out = str(tmp_path / "results" / "endings.json")  # --out's directory is made if missing
    ckpts = [os.path.join(micro_run, f) for f in ("sft.pt", "rl.pt")]
    res = experiments.endings({"both": ckpts}, MICRO.eval_episodes, out)
    per = res["arms"]["both"]["checkpoints"]
    assert all(per[c]["same_as_summary"] is True for c in ckpts)
    assert sum(res["arms"]["both"]["shares"].values()) == pytest.approx(1.0)
    assert [e == "success" for c in ckpts for e in per[c]["endings"]] == [o for c in ckpts for o in per[c]["outcomes"]]
    assert json.load(open(out))["arms"]["both"]["shares"] == res["arms"]["both"]["shares"]


def test_lids_replay_the_training_episodes(micro_run, tmp_path):
    res = experiments.lids(micro_run, str(tmp_path / "lids.json"))
    assert set(res["sources"]) == {"demos", "play"}  # no --policy-episodes: no policy.npz
    for r in res["sources"].values():
        assert r["replays_recorded"] == r["episodes"] == len(r["end_deg"]) == 4  # the train split of 5
        assert r["ends_past"] <= r["passes"] and 0 <= r["frames_past"] <= r["passes"]
    assert json.load(open(tmp_path / "lids.json"))["sources"] == res["sources"]
    other = tmp_path / "duck"
    other.mkdir()
    json.dump({**json.load(open(os.path.join(micro_run, "config.json"))), "task": "duck"}, open(other / "config.json", "w"))
    with pytest.raises(ValueError, match="not a laptop run"):
        experiments.lids(str(other), str(tmp_path / "no.json"))
    assert not (tmp_path / "no.json").exists()


def test_within_group_auroc_ignores_groups_with_one_outcome():
    score = np.array([[0.1, 0.9, 0.5], [3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])
    truth = np.array([[False, True, False], [True, True, True], [True, False, False]])
    assert experiments._within_groups(score, truth) == (0.5, 2)  # group 0: 1.0, group 2: 0.0; group 1 has no failure


def test_q2_writes_three_arms_per_trial(tmp_path):
    results = tmp_path / "q2.json"
    cfg = replace(MICRO, out=str(tmp_path / "q2"), eval_episodes=2).resolved()
    summary = experiments.q2(cfg, [0, 1], cfg.out, str(results))
    saved = json.load(open(results))
    assert saved["first_seed"] == train.EVAL_SEED and saved["episodes"] == 2 and saved["seeds"] == [0, 1]
    assert set(saved["arms"]) == {"sft", "rl_learned", "rl_sim", "action_only"}
    assert all(len(saved["arms"][arm][s]) == 2 for arm in saved["arms"] for s in ("0", "1"))
    assert summary["pooled"]["sft"]["episodes"] == 4
    # the second seed shares the first's world model; its simulator arm shares its SFT model
    q2 = tmp_path / "q2"
    assert os.stat(q2 / "seed1" / "world_model.pt").st_ino == os.stat(q2 / "seed0" / "world_model.pt").st_ino
    assert os.stat(q2 / "seed1_sim" / "sft.pt").st_ino == os.stat(q2 / "seed1" / "sft.pt").st_ino
    # a subset of the arms reuses the finished runs and reports the same trials
    subset = experiments.q2(cfg, [0, 1], cfg.out, str(tmp_path / "q2_subset.json"), arms=("sft", "rl_learned"))
    assert set(subset["arms"]) == {"sft", "rl_learned"} and subset["arms"]["sft"] == saved["arms"]["sft"]
    # each seed from its own finished runs ({seed}); with a critic the learned arm's RL is new, while
    # the simulator's arm, which takes no critic, is the finished one, only evaluated again
    again = replace(cfg, out=str(tmp_path / "q2b"), critic=str(q2 / "seed0" / "world_model.pt"))
    other = experiments.q2(again, [0, 1], again.out, str(tmp_path / "q2b.json"),
                           init_from=f"{q2}/seed{{seed}},{q2}/seed{{seed}}_sim", arms=("sft", "rl_learned", "rl_sim"))
    for run in ("seed1", "seed1_sim"):
        assert os.stat(tmp_path / "q2b" / run / "sft.pt").st_ino == os.stat(q2 / "seed1" / "sft.pt").st_ino
    assert os.stat(tmp_path / "q2b" / "seed1_sim" / "rl.pt").st_ino == os.stat(q2 / "seed1_sim" / "rl.pt").st_ino
    assert os.stat(tmp_path / "q2b" / "seed1" / "rl.pt").st_ino != os.stat(q2 / "seed1" / "rl.pt").st_ino
    assert other["arms"]["rl_sim"] == saved["arms"]["rl_sim"] and other["arms"]["sft"] == saved["arms"]["sft"]
    # a run made before a field existed is read at that field's value then: --wm-arch's was patch, as
    # this run's, though the default is now unet
    older = json.load(open(q2 / "seed0_sim" / "config.json"))
    del older["wm_patch"], older["wm_arch"]
    train.write_json(str(q2 / "seed0_sim" / "config.json"), older)
    table = experiments.gather([str(q2 / "seed0"), str(q2 / "seed0_sim")], str(tmp_path / "sweep.json"))
    assert table["runs"][1]["settings"] == {"world_model": "sim"}
    assert table["runs"][1]["config"]["wm_patch"] == train.Config().wm_patch
    assert all(c["sim_success"] is not None for c in table["runs"][1]["curve"])
    rl = [o for r in table["runs"] for o in r["eval"]["rl"]["outcomes"]]
    assert table["pooled"]["rl"]["episodes"] == 4 and table["pooled"]["rl"]["successes"] == sum(rl)


def test_the_truth_curve_replays_the_run(micro_run):
    res = experiments.truth_curve(micro_run)
    original = {r["iteration"]: r for r in train.read_metrics(os.path.join(micro_run, "metrics.jsonl"), "rl")}
    assert [r["iteration"] for r in res["curve"]] == list(range(1, MICRO.iterations + 1))
    assert all(r["reward"] == original[r["iteration"]]["reward"] for r in res["curve"])  # the same updates
    assert all(0 <= r["true_success"] <= 1 for r in res["curve"])
    assert json.load(open(os.path.join(micro_run, "truth_curve.json"))) == res


def test_the_truth_curve_replays_fresh_resets_and_model_goals(micro_run, tmp_path):
    out = str(tmp_path / "resets")
    train.run(replace(MICRO, out=out, resets=3, goal_image="model"), init_from=micro_run)
    res = experiments.truth_curve(out)
    original = {r["iteration"]: r for r in train.read_metrics(os.path.join(out, "metrics.jsonl"), "rl")}
    assert [r["reward"] for r in res["curve"]] == [original[r["iteration"]]["reward"] for r in res["curve"]]


def test_the_truth_curve_refuses_a_simulator_run(tmp_path, capsys):
    run = tmp_path / "sim"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"world_model": "sim"}))
    with pytest.raises(SystemExit):
        experiments.main(["curve", "--run", str(run)])
    assert "sim_success" in capsys.readouterr().err
