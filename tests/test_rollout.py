from dataclasses import replace

import numpy as np
import pytest
import torch

import reward
import rollout
import ur5
from test_train import fake_episode
from wam import WAMConfig, WorldActionModel
from world_model import ActionConditionedWorldModel, WMConfig


def models(seed=0):
    torch.manual_seed(seed)
    wam = WorldActionModel(WAMConfig(image_size=32, latent_size=16, width=32, depth=1, head_width=32, head_depth=1,
                                     heads=2))
    wm = ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", width=32, depth=1, heads=2))
    with torch.no_grad():
        for p in list(wam.parameters()) + list(wm.parameters()):
            p.normal_(0, 0.05)
    return wam, wm.freeze()


def resets(B=2, seed=0):
    rng = np.random.default_rng(seed)
    q = ur5.JOINT_LIMITS.mean(1) + np.array([0.0, -1.2, 1.5, -1.8, -1.57, 0.0])
    pose = np.append(ur5.tcp_pose(q), 0.0)
    return [rollout.Reset(rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8), "close the laptop",
                          rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8), pose) for _ in range(B)]


def test_resample_constant_and_linear():
    knots = np.zeros((1, 5, 7))
    knots[..., :3] = [0.3, -0.2, 0.5]
    knots[..., 3:6] = [0.1, 2.0, -0.3]
    knots[..., 6] = 0.5
    out = rollout.resample_poses(knots, 10, 20, 8)
    assert out.shape == (1, 8, 7) and np.allclose(out, knots[:, :1], atol=1e-12)
    lin = knots.copy()
    lin[..., 0] = np.arange(5) * 0.1  # x moves 1 cm per ms... 0.1 m per knot
    lin[..., 6] = np.arange(5) / 4
    out = rollout.resample_poses(lin, 10, 20, 8)
    t = np.arange(1, 9) / 20 * 10  # query times in knot units
    assert np.allclose(out[0, :, 0], 0.1 * t) and np.allclose(out[0, :, 6], t / 4)
    assert np.allclose(rollout.resample_poses(lin, 10, 20, 10)[0, -2:, 0], 0.4)  # past the end: hold


def test_resample_pure_rotation_is_slerp():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    knots = np.zeros((3, 7))
    knots[:, 3:6] = np.outer([0.0, 0.8, 1.6], axis)  # constant angular rate about one axis
    out = rollout.resample_poses(knots, 10, 40, 8)
    expect = np.outer(0.8 * np.arange(1, 9) / 4, axis)
    assert np.allclose(out[:, 3:6], expect, atol=1e-9) and np.allclose(out[:, :3], 0)
    # Slerp, not a linear blend of rotation vectors: across the +-pi seam it takes the short way.
    seam = np.zeros((2, 7))
    seam[0, 3:6], seam[1, 3:6] = [0, 0, np.pi - 0.1], [0, 0, -(np.pi - 0.1)]
    mid = rollout.resample_poses(seam, 1, 2, 1)[0, 3:6]
    assert np.allclose(np.abs(mid), [0, 0, np.pi], atol=1e-6)


def test_T_a_matches_forward_kinematics_at_the_targets():
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, (2, 8, 6))
    actions = torch.as_tensor(np.concatenate([q, rng.uniform(0, 1, (2, 8, 1))], -1), dtype=torch.float32)
    start = torch.as_tensor(np.append(ur5.tcp_pose(q[:, 0] * 0.9), np.zeros((2, 1)), -1), dtype=torch.float32)
    poses = rollout.T_a(actions, start, control_hz=10, pose_hz=20)
    assert poses.shape == (2, 16, 7) and poses.dtype == torch.float32
    T = ur5.forward_kinematics(actions[..., :6].double().numpy())
    at_targets = poses[:, 1::2].double().numpy()  # 20 Hz samples 2, 4, ... are the 10 Hz targets
    assert np.allclose(at_targets[..., :3], T[..., :3, 3], atol=1e-5)
    assert np.allclose(ur5.rotvec_to_matrix(at_targets[..., 3:6]), T[..., :3, :3], atol=1e-5)
    assert np.allclose(at_targets[..., 6], actions[..., 6].numpy(), atol=1e-6)
    assert np.allclose(poses[:, 0, :3].numpy(), ((start[:, :3].numpy() + T[:, 0, :3, 3]) / 2), atol=1e-5)
    with pytest.raises(ValueError, match="integer"):
        rollout.T_a(actions[:, :3], start, 10, 15)


def test_ext_obs_takes_the_last_frame():
    video = torch.zeros(2, 3, 2, 3, 4, 4)
    video[:, -1, 1, 0] = 200.4
    obs = rollout.ext_obs(video)
    assert obs.dtype == np.uint8 and obs.shape == (2, 2, 4, 4, 3)
    assert np.all(obs[:, 1, ..., 0] == 200) and np.all(obs[:, 0] == 0) and np.all(obs[:, 1, ..., 1:] == 0)
    with pytest.raises(ValueError, match="video_w"):
        rollout.ext_obs(video[0])


def test_rollout_shapes_determinism_and_batching():
    wam, wm = models()
    calls = []
    sample = wam.sample_latent
    wam.sample_latent = lambda cond, *a, **k: calls.append(len(cond)) or sample(cond, *a, **k)
    r = rollout.cross_model_rollout(wam, wm, resets(), 3, 2, generator=torch.Generator().manual_seed(0), num_steps=2,
                                    on_chunk=lambda n: calls.append(f"chunk {n}"))
    assert calls == [6, "chunk 1", 6, "chunk 2"]  # one batched WAM call per chunk for all B * G members
    assert r.z.shape == (2, 3, 2, wam.dim) and r.actions.shape == (2, 3, 2, 8, 7)
    assert r.video_c.shape == (2, 3, 2, 5, 2, 3, 16, 16) and r.video_w.shape == (2, 3, 2, 8, 2, 3, 16, 16)
    assert r.rewards.shape == r.r_traj.shape == (2, 3, 2) and r.r_goal.shape == (2, 3)
    assert r.probe_tau.shape == (12, 4) and r.probe_eps.shape == (12, 4, wam.dim)
    # cond rows follow z.reshape(-1, D_z): the conditioning part of z is the condition.
    assert torch.equal(r.cond.latent, r.z.reshape(12, -1)[:, : wam.n_cond])
    assert torch.allclose(r.rewards[..., :-1], r.r_traj[..., :-1]) and torch.allclose(r.rewards[..., -1], r.r_traj[..., -1] + r.r_goal)
    # Members of a group share the reset but not the noise.
    assert not torch.equal(r.z[0, 0], r.z[0, 1])
    assert np.array_equal(r.observations[0, 0, 0], r.observations[0, 1, 0])
    wam.sample_latent = sample
    r2 = rollout.cross_model_rollout(wam, wm, resets(), 3, 2, generator=torch.Generator().manual_seed(0), num_steps=2)
    assert torch.equal(r.z, r2.z) and torch.equal(r.rewards, r2.rewards) and torch.equal(r.probe_eps, r2.probe_eps)


@pytest.mark.parametrize("generative, share_noise, samples", [(False, False, 1), (True, False, 1), (True, True, 1),
                                                               (True, False, 2)])
def test_a_split_of_the_groups_rolls_out_what_the_whole_batch_does(generative, share_noise, samples):
    wam, _ = models()
    torch.manual_seed(1)
    wm = ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", width=32, depth=1, heads=2, generative=generative,
                                              sample_steps=2)).freeze()
    def roll(part):
        return rollout.cross_model_rollout(wam, wm, resets(3), 2, 2, generator=torch.Generator().manual_seed(0),
                                           num_steps=2, part=part, share_noise=share_noise, samples=samples)
    whole, parts = roll(None), [roll(range(0, 1)), roll(range(1, 3))]
    for key in ("z", "probe_tau", "probe_eps", "actions", "video_w", "rewards", "r_goal"):
        assert torch.allclose(getattr(whole, key).float(), torch.cat([getattr(p, key) for p in parts]).float(),
                              atol=1e-3), key
    assert not torch.equal(parts[0].z, parts[1].z[:1])  # the parts' noise is their own rows, not a fresh draw


def test_shared_noise_gives_a_group_one_draw_per_chunk():
    wam, _ = models()
    wm = ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", width=32, depth=1, heads=2, generative=True,
                                              sample_steps=2)).freeze()
    seen, predict = [], wm.predict
    wm.predict = lambda *a, noise=None, **k: seen.append(noise) or predict(*a, noise=noise, **k)
    def roll(**kw):
        return rollout.cross_model_rollout(wam, wm, resets(2), 3, 2, generator=torch.Generator().manual_seed(0),
                                           num_steps=2, **kw)
    shared = roll(share_noise=True)
    for noise in seen:  # [B * G, noise_dim] per chunk: one row per group of 3
        assert all(torch.equal(noise[m], noise[3 * (m // 3)]) for m in range(6)) and not torch.equal(noise[0], noise[3])
    assert not torch.equal(seen[0], seen[1])  # a fresh draw for every chunk
    own = roll()
    assert not torch.equal(seen[-1][0], seen[-1][1])  # without it each member draws its own
    assert torch.equal(shared.z[:, :, 0], own.z[:, :, 0]) and not torch.equal(shared.video_w, own.video_w)
    with pytest.raises(ValueError, match="share_noise and samples > 1 need a generative world model"):
        rollout.cross_model_rollout(wam, models()[1], resets(), 3, 2, share_noise=True)


def test_samples_average_the_reward_over_further_draws_and_the_first_is_the_observation():
    wam, _ = models()
    wm = ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", width=32, depth=1, heads=2, generative=True,
                                              sample_steps=2))
    with torch.no_grad():  # weights large enough that the draws part visibly
        for p in wm.parameters():
            p.normal_(0, 0.05)
    wm, other = wm.freeze(), models(seed=1)[1]
    seen, decoded = [], []
    predict, decode = wm.predict, wam.decode
    wm.predict = lambda *a, **k: seen.append(predict(*a, **k)) or seen[-1]
    wam.decode = lambda z: decoded.append(decode(z)) or decoded[-1]
    def roll(**kw):
        seen.clear(), decoded.clear()
        return rollout.cross_model_rollout(wam, wm, resets(), 3, 2, generator=torch.Generator().manual_seed(0),
                                           num_steps=2, critics=(other,), **kw)
    one = roll()
    three = roll(samples=3)
    assert len(seen) == 6 and not torch.equal(seen[0], seen[1])  # three draws of each chunk
    for key in ("z", "actions", "video_w"):  # the first is V^W, and the rollout is the one S = 1 gives
        assert torch.equal(getattr(three, key), getattr(one, key)), key
    video_c = decoded[0][0][:, 1:]
    start = rollout.consequence_start(wam, wm)
    expect = torch.stack([reward.trajectory_reward(video_c, v[:, start:], wam.config.future_frames)
                          for v in seen[:3]]).mean(0)
    assert torch.allclose(three.r_traj[..., 0].flatten(), expect)
    assert not torch.allclose(one.r_traj[..., 0].flatten(), expect)
    goal = wm.resize(rollout.as_video(np.stack([r.goal for r in resets()]))[:, 0]).repeat_interleave(3, 0)
    expect = torch.stack([reward.goal_reward(v[:, -1], goal) for v in seen[3:]]).mean(0)  # the last chunk's
    assert torch.allclose(three.r_goal.flatten(), expect)
    critic, _ = rollout.start_history(other, resets(), 3, wam.config.control_hz).predict(
        three.actions[:, :, 0].flatten(0, 1))
    expect = torch.stack([reward.disagreement(v, [critic]) for v in seen[:3]]).mean(0)
    assert torch.allclose(three.disagreement[..., 0].flatten(), expect, rtol=1e-4)
    with pytest.raises(ValueError, match="samples > 1 need a generative world model"):
        rollout.cross_model_rollout(wam, models()[1], resets(), 3, 1, samples=2)
    with pytest.raises(ValueError, match="samples must be >= 1"):
        rollout.cross_model_rollout(wam, wm, resets(), 3, 1, samples=0)


def test_critics_disagreement_is_subtracted_from_the_reward():
    wam, wm = models()
    other = models(seed=1)[1]
    def roll(**kw):
        return rollout.cross_model_rollout(wam, wm, resets(), 3, 2, generator=torch.Generator().manual_seed(0),
                                           num_steps=2, **kw)
    base, same, pen = roll(), roll(critics=(wm,), lam_unc=2.0), roll(critics=(other,), lam_unc=0.5)
    assert base.disagreement is None and torch.equal(same.disagreement, torch.zeros(2, 3, 2))
    assert torch.equal(same.rewards, base.rewards)  # a model agrees with itself
    assert torch.equal(pen.z, base.z) and torch.equal(pen.video_w, base.video_w)  # critics score, never steer
    assert (pen.disagreement > 0).all() and torch.allclose(pen.rewards, base.rewards - 0.5 * pen.disagreement)
    # chunk 0: the critic's prediction of the same actions from the same (reset) history
    first, _ = rollout.start_history(other, resets(), 3, wam.config.control_hz).predict(pen.actions[:, :, 0].flatten(0, 1))
    expect = reward.disagreement(base.video_w[:, :, 0].flatten(0, 1), [first.round()]).reshape(2, 3)
    assert torch.allclose(pen.disagreement[..., 0], expect, rtol=0.02)
    flow = ActionConditionedWorldModel(WMConfig(image_size=16, arch="patch", width=32, depth=1, heads=2, generative=True)).freeze()
    with pytest.raises(ValueError, match="critics must be regression world models"):
        roll(critics=(flow,))


def test_next_observation_comes_from_the_world_model_never_the_imagination():
    wam, wm = models()
    decode = wam.decode
    outs = []
    for fill in (0.0, 255.0):  # two WAMs that differ only in the imagined video they decode
        wam.decode = lambda z, fill=fill: (torch.full_like(decode(z)[0], fill), decode(z)[1])
        outs.append(rollout.cross_model_rollout(wam, wm, resets(), 2, 3, generator=torch.Generator().manual_seed(1),
                                                num_steps=2))
    a, b = outs
    assert np.array_equal(a.observations, b.observations) and torch.equal(a.video_w, b.video_w)
    assert not torch.equal(a.r_traj, b.r_traj)
    for k in range(2):  # o_{k+1} = Ext_obs(V^W_k)
        assert np.array_equal(a.observations[:, :, k + 1], rollout.ext_obs(a.video_w[:, :, k].flatten(0, 1).float())
                              .reshape(a.observations[:, :, k + 1].shape))


def test_trajectory_reward_spans_the_same_interval():
    wam, wm = models()
    assert rollout.consequence_start(wam, wm) == 1  # V^C at 0.2 .. 0.8 s, V^W at 0.1 .. 0.8 s
    slow = WorldActionModel(replace(wam.config, control_hz=5.0))  # its chunk ends at 1.6 s, the world model's at 0.8 s
    with pytest.raises(ValueError, match="ends"):
        rollout.consequence_start(slow, wm)


def test_pose_stream_hits_the_commanded_targets():
    ep = fake_episode()
    stream = rollout.episode_poses(ep, 10, 20)
    assert np.allclose(stream[0, :6], ep["tcp"][0]) and stream[0, 6] == ep["gripper"][0]
    assert np.allclose(stream[2::2, :3], ur5.forward_kinematics(ep["actions"][:, :6])[:, :3, 3], atol=1e-5)


def test_reset_states_come_from_demonstrations():
    ep = fake_episode()
    (r,) = rollout.resets_from([ep])
    assert isinstance(r, rollout.Reset) and np.array_equal(r.images, ep["images"][0])
    assert np.array_equal(r.goal, ep["images"][-1]) and np.allclose(r.pose[:6], ep["tcp"][0])


def sim_resets(env, seeds):
    out = []
    for s in seeds:
        obs = env.reset(s)
        out.append(rollout.Reset(obs.images, env.instruction, obs.images, np.append(obs.tcp, obs.gripper), s))
    return out


def test_the_simulator_as_world_model_is_the_simulator():
    wam, _ = models()
    oracle = rollout.SimulatorWorldModel("laptop", 16, ("front", "wrist"), 32, wam.config.chunk, wam.config.control_hz)
    env = ur5.UR5Sim("laptop", image_size=32, cameras=("front", "wrist"))
    r = rollout.cross_model_rollout(wam, oracle, sim_resets(env, (3, 4)), 2, 2,
                                    generator=torch.Generator().manual_seed(0), num_steps=2)
    assert r.sim_success.shape == (2, 2) and r.sim_success.dtype == torch.bool
    assert r.video_w.shape[3] == wam.config.chunk  # one frame per control step
    # Member (1, 1), interleaved with three others on one simulator, is what a fresh simulator does.
    env.reset(4)
    frames = [env.step(row[None]).images for k in range(2) for row in r.actions[1, 1, k].double().numpy()]
    want = oracle.resize(rollout.as_video(np.stack(frames))[:, 0]).round().to(torch.uint8)
    assert torch.equal(r.video_w[1, 1].flatten(0, 1), want)
    assert np.array_equal(r.observations[1, 1, 1], rollout.ext_obs(r.video_w[1, 1, 0].float()[None])[0])
    with pytest.raises(ValueError, match="simulator seed"):
        rollout.cross_model_rollout(wam, oracle, [replace(sim_resets(env, (3,))[0], seed=None)], 2, 1, num_steps=2)


def test_the_simulator_as_world_model_reports_true_success():
    oracle = rollout.SimulatorWorldModel("laptop", 16, ("front",), 32, 8, 10.0)
    env = ur5.UR5Sim("laptop", image_size=32, cameras=("front",))
    history = rollout.SimulatorHistory(oracle, sim_resets(env, (3,)), 2)
    expert = torch.as_tensor(ur5.record_episode(env, ur5.expert_policy(env), seed=3)["actions"]).reshape(-1, 8, 7)
    hold = torch.as_tensor(env.reset(3).joints)
    for chunk in expert:  # member 0 follows the expert, member 1 holds still
        still = torch.cat([hold, torch.zeros(1, dtype=hold.dtype)]).expand(8, 7)
        video, _ = history.predict(torch.stack([chunk, still]))
        history.advance(video, None)
    assert history.success.tolist() == [True, False]


def test_chunks_index_frames_actions_and_poses():
    eps = [fake_episode(12, 0, V=2), fake_episode(9, 1, V=2)]
    data = rollout.Chunks(eps, WAMConfig(), WMConfig(image_size=16))
    assert len(data) == 21
    idx = np.array([0, 10, 12, 20])  # episode 0 at t = 0 and 10, episode 1 at t = 0 and 8
    b = data.wam_batch(idx, [2, 4, 6, 8])
    assert b["video"].shape == (4, 5, 2, 3, 16, 16)
    assert b["video"][:, :, 0, 0, 0, 0].tolist() == [[0, 2, 4, 6, 8], [10, 12, 12, 12, 12], [0, 2, 4, 6, 8],
                                                     [8, 9, 9, 9, 9]]
    assert torch.allclose(b["actions"][1, :2], torch.as_tensor(eps[0]["actions"][10:12], dtype=torch.float32))
    assert torch.allclose(b["actions"][1, 2:], torch.as_tensor(eps[0]["actions"][11], dtype=torch.float32).expand(6, 7))
    wm = WMConfig(image_size=16)
    w = data.wm_batch(idx, wm)
    assert w["images"][:, :, 0, 0, 0, 0].tolist() == [[0, 0], [9, 10], [0, 0], [7, 8]]
    longer = data.wm_batch(idx, WMConfig(image_size=16, history_frames=3))["images"]  # the start holds before t = 0
    assert longer[:, :, 0, 0, 0, 0].tolist() == [[0, 0, 0, 0], [7, 8, 9, 10], [0, 0, 0, 0], [5, 6, 7, 8]]
    assert w["target"][:, :, 0, 0, 0, 0].tolist()[1] == [11, 12, 12, 12, 12, 12, 12, 12]
    stream = rollout.episode_poses(eps[0], 10, 20)
    assert stream.shape == (25, 7)
    assert torch.allclose(w["poses_history"][1], torch.as_tensor(stream[17:21], dtype=torch.float32))
    assert torch.allclose(w["poses_future"][1, :4], torch.as_tensor(stream[21:25], dtype=torch.float32))
    assert torch.allclose(w["poses_future"][1, 4:], torch.as_tensor(stream[24], dtype=torch.float32).expand(12, 7))
    assert torch.allclose(w["poses_history"][0], torch.as_tensor(stream[0], dtype=torch.float32).expand(4, 7))
    # A later call of the same clips (rollout_loss) is the example `offset` steps on; past the end all holds.
    later, direct = data.wm_batch(idx[:1], wm, 8), data.wm_batch(np.array([8]), wm)
    assert all(torch.equal(later[k], direct[k]) for k in direct)
    end, stream1 = data.wm_batch(idx[3:], wm, 8), rollout.episode_poses(eps[1], 10, 20)
    assert end["images"][0, :, 0, 0, 0, 0].tolist() == [9, 9] and end["target"][0, :, 0, 0, 0, 0].tolist() == [9] * 8
    for key in ("poses_history", "poses_future"):
        assert torch.allclose(end[key][0], torch.as_tensor(stream1[-1], dtype=torch.float32).expand_as(end[key][0]))


def test_model_goals_are_the_world_models_own_prediction_of_the_episode():
    _, wm = models()
    eps = [fake_episode(16, s, V=2) for s in range(2)]
    eps[0]["images"] = np.random.default_rng(0).integers(0, 256, eps[0]["images"].shape, dtype=np.uint8)
    goals = rollout.model_goals(wm, eps, 10.0)
    assert len(goals) == 2 and goals[0].shape == (2, 16, 16, 3) and goals[0].dtype == np.uint8
    history = rollout.WorldModelHistory(wm, eps[0]["images"][:1], np.append(eps[0]["tcp"][0], eps[0]["gripper"][0])[None], 10.0)
    for chunk in torch.as_tensor(eps[0]["actions"]).split(8):
        video, future = history.predict(chunk[None])
        history.advance(video, future)
    assert np.array_equal(goals[0], rollout.ext_obs(video)[0])
    assert not np.array_equal(goals[0], eps[0]["images"][-1])  # the model's goal, not the recorded frame
