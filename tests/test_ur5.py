"""The simulated UR5 (ur5.py): kinematics, determinism, experts, safety, snapshots, episodes."""
import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import ur5

ROOT = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def envs():
    """One simulator per task, shared: building one (and its GL context) costs more than a test."""
    return {task: ur5.UR5Sim(task, seed=0) for task in ur5.TASKS}


@pytest.fixture(scope="module")
def mujoco(envs):
    """mujoco as the first UR5Sim imported it (after choosing the headless GL backend)."""
    import mujoco
    return mujoco


def arm_qpos(env):
    return [env.model.joint(n).qposadr[0] for n in ur5.JOINT_NAMES]


def arm_dofs(env):
    return [env.model.joint(n).dofadr[0] for n in ur5.JOINT_NAMES]


def run(env, policy, seed):
    """Success of ``policy`` within the task's time limit, stopping at the first success."""
    return ur5.record_episode(env, policy, seed)["success"]


def test_importing_has_no_side_effects_and_kinematics_need_only_numpy():
    script = textwrap.dedent("""
        import os, sys
        before, modules = dict(os.environ), set(sys.modules)
        import ur5
        assert dict(os.environ) == before, "import ur5 changed os.environ"
        new = {name.split(".")[0] for name in set(sys.modules) - modules} - set(sys.stdlib_module_names)
        assert new == {"ur5", "numpy"}, new
        # The UR5's zero pose: tool0 at (a2 + a3, -(d4 + d6), d1 - d5).
        assert abs(ur5.forward_kinematics([0.0] * 6)[:3, 3] - [-0.81725, -0.19145, -0.005491]).max() < 1e-12
        assert abs(ur5.tcp_pose(ur5.HOME)[:3] - ur5.forward_kinematics(ur5.HOME)[:3, 3]).max() == 0
        assert "mujoco" not in sys.modules
        ur5.UR5Sim("laptop", cameras=("front",), image_size=16)  # only now: mujoco, and its defaults
        assert "mujoco" in sys.modules
        assert (os.environ["MUJOCO_GL"], os.environ["LP_NUM_THREADS"]) == ("egl", "0")
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr


@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="torch is not installed (a project dependency)")
def test_rendering_before_torch_loads_triton_does_not_crash():
    # A renderer first, then triton (torch's AdamW loads it lazily): on Mesa's EGL this order used
    # to segfault inside triton's static initialisers.
    script = textwrap.dedent("""
        import importlib.util
        import numpy as np
        import ur5
        env = ur5.UR5Sim("laptop", cameras=("front",), image_size=16)
        first = env.observe().images
        if importlib.util.find_spec("triton") is not None:
            import triton
        import torch
        p = torch.nn.Parameter(torch.ones(3))
        opt = torch.optim.AdamW([p], lr=0.1)
        p.square().sum().backward()
        opt.step()
        assert torch.all(p < 1), p
        assert np.array_equal(env.observe().images, first)  # same state, same picture
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl"},
                          capture_output=True, text=True, timeout=300)
    how = f"signal {-done.returncode}" if done.returncode < 0 else f"exit status {done.returncode}"
    assert done.returncode == 0, f"{how}:\n{done.stderr}"


def test_tool0_site_equals_dh_forward_kinematics(envs, mujoco):
    env = envs["laptop"]
    d = mujoco.MjData(env.model)
    rng = np.random.default_rng(0)
    for q in rng.uniform(ur5.JOINT_LIMITS[:, 0], ur5.JOINT_LIMITS[:, 1], (20, 6)):
        d.qpos[arm_qpos(env)] = q
        mujoco.mj_kinematics(env.model, d)
        T = ur5.forward_kinematics(q)
        site = env.model.site("tool0").id
        assert np.abs(d.site_xpos[site] - T[:3, 3]).max() < 1e-9
        assert np.abs(d.site_xmat[site].reshape(3, 3) - T[:3, :3]).max() < 1e-9


def test_observation_layout_and_tcp(envs):
    env = envs["duck"]
    obs = env.reset(3)
    assert obs.images.shape == (2, 64, 64, 3) and obs.images.dtype == np.uint8
    assert obs.joints.shape == (6,) and np.allclose(obs.joints, env.home)
    assert obs.tcp.shape == (6,) and np.allclose(obs.tcp, ur5.tcp_pose(obs.joints), atol=1e-9)
    assert obs.gripper == 0.0 and obs.time == 0.0
    # The views come in the order asked for.
    swapped = ur5.UR5Sim("duck", cameras=("wrist", "front")).reset(3).images
    assert np.array_equal(swapped[::-1], obs.images)


def test_observed_tcp_is_the_pose_of_the_observed_joints(envs):
    env = envs["laptop"]
    env.reset(1)  # a scene whose laptop is clear of this swing
    far = np.append(env.home + [1.2, -0.4, 0.5, 1.2, 1.2, 1.2], 0.0)[None]
    moving = [env.step(far) for _ in range(3)]
    assert np.abs(env.data.qvel[arm_dofs(env)]).max() > 0.9 * ur5.MAX_JOINT_SPEED
    resting = [env.step(far) for _ in range(20)]
    assert np.abs(env.data.qvel[arm_dofs(env)]).max() < 1e-3
    for obs in moving + resting:
        want = ur5.tcp_pose(obs.joints)
        assert np.abs(obs.tcp[:3] - want[:3]).max() < 1e-9  # m
        assert np.abs(obs.tcp[3:] - want[3:]).max() < 1e-9  # rotation vector


@pytest.mark.parametrize("task", ur5.TASKS)
def test_reset_is_deterministic_per_seed(envs, task):
    env = envs[task]
    a = env.reset(11)
    qpos, instruction = env.data.qpos.copy(), env.instruction
    env.reset(12)
    assert not np.array_equal(env.data.qpos, qpos)  # another seed, another scene
    b = env.reset(11)
    assert np.array_equal(env.data.qpos, qpos) and env.instruction == instruction
    assert np.array_equal(a.images, b.images)
    assert env.seed == 11


def test_constructor_seed_fixes_the_seed_sequence():
    a, b, c = (ur5.UR5Sim("laptop", cameras=("front",), seed=s) for s in (5, 5, 6))
    assert a.seed == b.seed != c.seed
    first = a.seed
    assert np.array_equal(a.reset().images, b.reset().images)
    assert a.seed == b.seed != first


def test_duck_instruction_cycles_through_the_colours(envs):
    env = envs["duck"]
    said = [env.reset(s) and env.instruction for s in range(4)]
    assert said == [f"put the {c} duck in the basket" for c in ("red", "yellow", "green", "blue")]


@pytest.mark.parametrize("task,seeds", [("laptop", (0, 1, 2)), ("duck", (0, 1, 2, 3)), ("pusht", (0,)),
                                        ("cup", (0,))])
def test_expert_succeeds_and_doing_nothing_fails(envs, task, seeds):
    env = envs[task]
    for seed in seeds:
        assert run(env, ur5.expert_policy(env), seed), f"{task} expert failed on seed {seed}"
        assert env.clamp_count == 0  # the expert never asks for more than the arm can do
    assert not run(env, ur5.hold_policy, seeds[0])


def test_expert_chunk_from_a_state_the_expert_did_not_reach(envs):
    env = envs["laptop"]
    env.reset(4)
    env.step(np.append(env.home + [0.2, 0.1, -0.1, 0.0, 0.2, 0.3], 0.7)[None].repeat(8, 0))
    chunk = env.expert_chunk(horizon=5)
    assert chunk.shape == (5, 7) and np.all(np.isfinite(chunk))
    for _ in range(env.max_chunks):
        env.step(env.expert_chunk())
        if env.success():
            break
    assert env.success()


def test_laptop_success_needs_the_base_in_place(envs, mujoco):
    env = envs["laptop"]
    env.reset(0)
    assert 95 <= env.success_parts()["lid_deg"] <= 115 and env.success_parts()["base_moved_cm"] == 0.0
    env.set_joint_qpos("lid", 0.0)
    mujoco.mj_forward(env.model, env.data)
    assert env.success()
    base = env.model.jnt_qposadr[env.model.joint("laptop").id]
    env.data.qpos[base] += 0.03
    mujoco.mj_forward(env.model, env.data)
    assert not env.success()
    parts = env.success_parts()
    assert (parts["lid_shut"], parts["base_in_place"]) == (True, False)
    assert (parts["lid_deg"], parts["base_moved_cm"]) == pytest.approx((0.0, 3.0))


def test_duck_success_counts_only_the_named_duck(envs, mujoco):
    env = envs["duck"]
    env.reset(1)  # yellow
    basket = env.model.body_pos[env.model.body("basket").id]

    def put(color, dx):
        env.set_free_body(f"duck_{color}", basket + [dx, 0, 0.01], 0.0)
        mujoco.mj_forward(env.model, env.data)

    put("red", 0.0)
    assert not env.success()  # the wrong duck
    put("yellow", 0.04)
    assert not env.success()  # the right one, but a wrong one with it
    assert env.success_parts() == {"target_in_basket": 1, "target_touched": 0, "others_in_basket": 1}
    env.set_free_body("duck_red", [-0.7, 0.3, 0.0], 0.0)
    mujoco.mj_forward(env.model, env.data)
    assert env.success()


def test_pusht_coverage_is_gym_pushts_score():
    task = ur5._PushT()
    goal = task.GOAL
    assert task.coverage(goal) == pytest.approx(1.0, abs=1e-12)
    # Shifted one unit along the stem: the bar lies on the stem's first unit, the stem overlaps
    # itself for two units: 3 of the T's 7 square units.
    along = ur5._yaw_matrix(goal[2])[:2, 1] * task.U
    assert task.coverage(goal + [*along, 0.0]) == pytest.approx(3 / 7, abs=1e-12)
    assert task.coverage(goal + [1.0, 0.0, 0.0]) == 0.0


def test_cup_success_is_a_released_nested_column(envs, mujoco):
    env = envs["cup"]
    env.reset(0)
    base = env.body_pos("cup_0")
    for i in range(1, 4):
        env.set_free_body(f"cup_{i}", base + [0, 0, ur5._Cup.BOTTOM * i], 0.0)
    mujoco.mj_forward(env.model, env.data)
    assert env.success()
    assert env.success_parts() == {"nested": 3, "touched": 0}
    env.set_free_body("cup_3", base + [0.02, 0, 0.012], 0.0)
    mujoco.mj_forward(env.model, env.data)
    assert not env.success()
    assert env.success_parts()["nested"] == 2


def test_targets_are_clamped_to_limits_and_speed_and_counted(envs):
    env = envs["laptop"]
    env.reset(0)
    max_step = ur5.MAX_JOINT_SPEED / env.control_hz
    chunk = np.tile(np.append(env.home, 0.5), (3, 1))
    chunk[:, 2] = 10.0  # the elbow far past its limit (pi) and far too fast
    chunk[1, 6], chunk[2, 6] = 1.5, -0.2  # gripper out of [0, 1]
    env.step(chunk)
    sent = env.last_command
    assert np.allclose(sent[:, 2], env.home[2] + max_step * np.arange(1, 4))
    assert np.allclose(sent[:, 6], [0.5, 1.0, 0.0])
    assert env.clamp_count == 3 + 2
    wild = np.tile(np.append(env.home, 0.0), (4, 1))
    wild[:, 0] = 3 * np.pi  # beyond +2 pi
    env.step(wild)
    assert np.abs(np.diff(np.vstack([sent[-1:], env.last_command])[:, :6], axis=0)).max() <= max_step + 1e-12
    assert np.all(env.last_command[:, :6] <= ur5.JOINT_LIMITS[:, 1])
    env.reset(0)
    assert env.clamp_count == 0


def test_measured_joint_speed_stays_near_the_limit():
    # At 200 Hz every physics step is observed; all joints are sent far away through free space.
    env = ur5.UR5Sim("laptop", control_hz=200, cameras=("front",), image_size=16)
    env.reset(1)  # a scene whose laptop is clear of this swing (contact would slow or kick a joint)
    far = np.append(env.home + [0.6, -0.6, 0.6, 0.6, 0.6, 0.6], 0.0)[None]
    top = 0.0
    for _ in range(40):
        env.step(far)
        top = max(top, np.abs(env.data.qvel[arm_dofs(env)]).max())
    # The setpoints move at exactly MAX_JOINT_SPEED; the servos follow within 15% (a joint that
    # starts from rest at full speed lags, torque-limited, then catches up).
    assert 0.95 * ur5.MAX_JOINT_SPEED < top <= 1.15 * ur5.MAX_JOINT_SPEED


@pytest.mark.parametrize("bad,error", [(np.full((2, 7), np.nan), ValueError), ([[0.0] * 7, [np.inf] * 7], ValueError),
                                       (np.zeros(7), ValueError), (np.zeros((2, 6)), ValueError),
                                       (np.zeros((0, 7)), ValueError),
                                       # anything but real numbers is refused, not coerced
                                       (np.ones((2, 7), bool), TypeError), (np.ones((2, 7), complex), TypeError),
                                       (np.full((2, 7), "0.1"), TypeError), ([[0.1] * 6 + ["open"]], TypeError),
                                       (np.full((2, 7), None), TypeError)])
def test_bad_chunks_raise_and_nothing_moves(envs, bad, error):
    env = envs["laptop"]
    env.reset(0)
    before = env.data.qpos.copy(), env.data.time
    with pytest.raises(error, match="chunk"):
        env.step(bad)
    assert np.array_equal(env.data.qpos, before[0]) and env.data.time == before[1]


def test_check_chunk_takes_integers_and_floats_and_names_ragged_rows():
    assert ur5.check_chunk(np.ones((1, 7), np.int32)).dtype == np.float64
    assert np.array_equal(ur5.check_chunk(np.full((2, 7), 0.5, np.float32)), np.full((2, 7), 0.5))
    with pytest.raises(ValueError, match="chunk"):
        ur5.check_chunk([[0.0] * 7, [0.0] * 6])


def test_bad_arguments_name_the_choices():
    with pytest.raises(ValueError, match="laptop.*duck.*pusht.*cup"):
        ur5.UR5Sim("drawer")
    with pytest.raises(ValueError, match="front.*wrist"):
        ur5.UR5Sim("laptop", cameras=("front", "top"))
    with pytest.raises(ValueError, match="control_hz"):
        ur5.UR5Sim("laptop", control_hz=7)
    with pytest.raises(ValueError, match="horizon"):
        ur5.UR5Sim("laptop").expert_chunk(0)


def test_stepping_a_chunk_equals_stepping_its_rows(envs):
    env = envs["duck"]
    chunk = np.append(env.home, 0.0) + np.linspace(0, 0.2, 5)[:, None] * [1, -1, 1, 0, 1, 1, 5]
    env.reset(2)
    env.step(chunk)
    once = env.data.qpos.copy()
    env.reset(2)
    for row in chunk:
        env.step(row[None])
    assert np.array_equal(env.data.qpos, once)


def test_scene_api_reads_back_what_it_set_and_names_what_it_expected(envs, mujoco):
    env = envs["duck"]
    env.reset(0)
    env.set_free_body("duck_blue", [-0.6, 0.1, 0.0], 0.7)
    mujoco.mj_forward(env.model, env.data)
    assert np.abs(env.body_pos("duck_blue") - [-0.6, 0.1, 0.0]).max() < 1e-12
    assert env.body_yaw("duck_blue") == pytest.approx(0.7, abs=1e-12)
    T = ur5.forward_kinematics(env.observe().joints)
    assert np.abs(env.tip() - (T[:3, 3] + ur5.PINCH * T[:3, 2])).max() < 1e-9  # PINCH along the tool axis
    laptop = envs["laptop"]
    laptop.set_joint_qpos("lid", 0.25)
    assert laptop.joint_qpos("lid") == 0.25
    with pytest.raises(ValueError, match="body of the duck scene, got 'lid'"):
        env.body_pos("lid")
    with pytest.raises(ValueError, match="free body.*'basket'"):
        env.set_free_body("basket", [0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="hinge or slide joint.*'laptop'"):
        laptop.joint_qpos("laptop")  # the base's free joint
    with pytest.raises(TypeError, match="name"):
        env.touching(3)


def test_simulate_on_copy_is_stepping_without_touching_the_episode(envs):
    env = envs["pusht"]
    env.reset(0)
    tip = env.tip()
    env.set_free_body("tee", [tip[0] + 0.06, tip[1] - 0.02, 0.0], 0.3)  # in the way of the push below
    low = [tip[0], tip[1], 0.035]
    tips = np.concatenate([ur5._line(tip, low, 0.02), ur5._line(low, np.add(low, [0.12, 0, 0]), 0.01)])
    rows = env.plan(tips, 0.0, np.zeros(len(tips)))
    qpos, time = env.data.qpos.copy(), env.data.time
    poses = env.simulate_on_copy(env.home, 0.0, rows, "tee")
    assert np.array_equal(env.data.qpos, qpos) and env.data.time == time
    stepped = []
    for row in rows:
        env.step(row[None])
        stepped.append([*env.body_pos("tee")[:2], env.body_yaw("tee")])
    assert np.array_equal(poses, stepped)
    assert np.linalg.norm(poses[-1, :2] - poses[0, :2]) > 0.02  # the block was pushed
    with pytest.raises(ValueError, match="gripper"):
        env.simulate_on_copy(env.home, 2.0, rows, "tee")


def play(env, chunks):
    """What a caller sees over ``chunks`` (an int: that many expert chunks)."""
    seen = []
    for k in range(chunks if isinstance(chunks, int) else len(chunks)):
        chunk = env.expert_chunk() if isinstance(chunks, int) else chunks[k]
        obs = env.step(chunk)
        seen.append((chunk, obs.images, obs.joints, obs.tcp, obs.gripper, obs.time, env.success(),
                     env.clamp_count, env.last_command.copy(), env.seed, env.instruction, env.expert_chunk()))
    return seen


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)


@pytest.mark.parametrize("task", ur5.TASKS)
def test_set_state_continues_exactly_from_get_state(envs, task):
    env = envs[task]
    env.reset(5)
    env.step(np.append(env.home + 0.5, 0.5)[None])  # clamped: clamp_count is part of the state
    env.step(env.expert_chunk())
    snapshot = env.get_state()
    first = play(env, 2)
    env.reset(6)  # another scene, instruction, duck colour, laptop start, planner cache
    env.step(env.expert_chunk())
    env.set_state(snapshot)
    assert_same(play(env, 2), first)
    env.set_state(snapshot)  # a snapshot is not used up
    assert_same(play(env, 2), first)


def test_branches_from_one_reset_interleave_exactly(envs):
    env = envs["duck"]
    env.reset(2)
    root = env.get_state()
    rng = np.random.default_rng(0)
    branches = [[np.append(env.home + rng.normal(0, 0.05, 6), rng.random())[None].repeat(4, 0) for _ in range(3)]
                for _ in range(2)]
    alone = []
    for chunks in branches:
        env.set_state(root)
        alone.append(play(env, chunks))
    states, together = [root, root], [[], []]
    for k in range(3):
        for b in range(2):
            env.set_state(states[b])
            together[b] += play(env, branches[b][k:k + 1])
            states[b] = env.get_state()
    assert_same(together[0], alone[0])
    assert_same(together[1], alone[1])
    assert not np.array_equal(alone[0][-1][2], alone[1][-1][2])  # two different futures


def test_a_snapshot_belongs_to_its_task(envs):
    with pytest.raises(ValueError, match="'laptop' task.*'duck'"):
        envs["duck"].set_state(envs["laptop"].get_state())
    with pytest.raises(TypeError, match="snapshot"):
        envs["duck"].set_state(envs["duck"].data.qpos.copy())


def test_visual_quality_can_be_set_to_mujocos_defaults():
    env = ur5.UR5Sim("laptop", cameras=("front",), image_size=32, seed=0)
    fast = env.observe().images
    env.set_visual_quality(**ur5._DEFAULT_QUALITY)
    assert env.model.vis.quality.shadowsize == 4096 and env.model.vis.quality.offsamples == 4
    slow = env.observe().images
    assert slow.shape == fast.shape and not np.array_equal(slow, fast)  # shadows, smoothed edges
    with pytest.raises(ValueError, match="numslices"):
        env.set_visual_quality(shadowsize=0, offsamples=0, numslices=-1, numstacks=6)


def test_episodes_record_and_round_trip(envs, tmp_path):
    env = envs["laptop"]
    ep = ur5.record_episode(env, ur5.expert_policy(env), seed=3, max_chunks=2, stop_on_success=False)
    T = 2 * ur5.CHUNK
    assert ep["images"].shape == (T + 1, 2, 64, 64, 3) and ep["actions"].shape == (T, 7)
    assert ep["joints"].shape == (T + 1, 6) and ep["gripper"].shape == (T + 1,) and ep["tcp"].shape == (T + 1, 6)
    assert (ep["seed"], ep["task"], ep["instruction"], ep["success"]) == (3, "laptop", "close the laptop", False)
    assert ep["successes"].shape == (T + 1,) and not ep["successes"].any()
    done = ur5.record_episode(env, ur5.expert_policy(env), seed=3)
    assert done["success"] and len(done["actions"]) % ur5.CHUNK == 0 and len(done["actions"]) < T * 5
    first = int(np.argmax(done["successes"]))  # success() per step: false until the lid shuts, then true
    assert done["successes"][-1] and first > 0 and not done["successes"][:first].any() and done["successes"][first:].all()
    path = tmp_path / "demos.npz"
    ur5.save_episodes(path, [ep, done])
    back = ur5.load_episodes(path)
    assert len(back) == 2
    for a, b in zip([ep, done], back):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], np.ndarray):
                assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k])
            else:
                assert type(a[k]) is type(b[k]) and a[k] == b[k]
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        ur5.load_episodes(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        ur5.load_episodes(tmp_path / "junk.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ValueError, match="cut.npz.* not a complete episode file.*delete it"):
        ur5.load_episodes(tmp_path / "cut.npz")


def test_an_interrupted_save_leaves_the_previous_file(envs, tmp_path, monkeypatch):
    env = envs["laptop"]
    ep = ur5.record_episode(env, ur5.hold_policy, seed=0, max_chunks=1)
    path = tmp_path / "demos.npz"
    ur5.save_episodes(path, [ep])
    saved = path.read_bytes()

    def half_then_interrupted(f, **arrays):
        f.write(saved[:len(saved) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", half_then_interrupted)
    with pytest.raises(KeyboardInterrupt):
        ur5.save_episodes(path, [ep, ep])
    assert path.read_bytes() == saved
    assert [p.name for p in tmp_path.iterdir()] == ["demos.npz"]  # no temporary file left
    monkeypatch.undo()
    assert len(ur5.load_episodes(path)) == 1
