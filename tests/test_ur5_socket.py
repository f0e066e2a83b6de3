"""The real-arm TCP driver against a fake UR controller on 127.0.0.1 (loopback only)."""
import gc
import socket
import struct
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path

import numpy as np
import pytest

from fake_ur_controller import FakeURController, pack_state
from ur5 import (JOINT_LIMITS, ConnectionLost, FollowingError, SafetyStop, UR5Error, UR5Socket, WatchdogTimeout,
                 forward_kinematics, parse_state, split_packets, tcp_pose)

Q0 = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
SERVO_PERIOD = 1 / 125
MAX_STEP = 0.5 / 125  # the default max_joint_speed per servo tick


@pytest.fixture
def make():
    """make(q0, fake options..., arm=dict(UR5Socket options)) -> (fake, arm); all closed afterwards."""
    made = []

    def _make(q0=Q0, arm=None, **fake_kw):
        fake = FakeURController(q0, **fake_kw)
        made.append(fake)
        # A generous watchdog except where a test wants it, so a loaded CI machine cannot trip it.
        arm = UR5Socket("127.0.0.1", fake.port, **{"watchdog": 0.5, **(arm or {})})
        made.append(arm)
        return fake, arm

    yield _make
    for thing in reversed(made):
        thing.close()


def chunk_of(qs, gripper=0.0):
    qs = np.atleast_2d(qs)
    return np.hstack([qs, np.broadcast_to(np.asarray(gripper, float).reshape(-1, 1), (len(qs), 1))])


def lines_after(fake, index):
    return [line for _, line in fake.lines[index:]]


def wait_for(condition, timeout=1.0):
    end = time.monotonic() + timeout
    while not condition() and time.monotonic() < end:
        time.sleep(0.005)
    return condition()


# ---- the packet format ------------------------------------------------------------------------


@pytest.mark.parametrize("length", [1044, 1060, 1108, 1116, 1500])
def test_parse_state_reads_the_documented_offsets_at_every_length(length):
    rng = np.random.default_rng(length)
    fields = dict(time=1234.5, q_target=rng.normal(size=6), q_actual=rng.normal(size=6),
                  qd_actual=rng.normal(size=6), tool_vector_actual=rng.normal(size=6),
                  robot_mode=7, safety_mode=3, qd_target=rng.normal(size=6), joint_modes=np.full(6, 253.0))
    state = parse_state(pack_state(length, **fields))
    assert state.time == 1234.5
    np.testing.assert_array_equal(state.q_target, fields["q_target"])
    np.testing.assert_array_equal(state.q_actual, fields["q_actual"])
    np.testing.assert_array_equal(state.qd_actual, fields["qd_actual"])
    np.testing.assert_array_equal(state.tool_vector, fields["tool_vector_actual"])
    assert (state.robot_mode, state.safety_mode) == (7, 3)


def test_parse_state_rejects_short_inconsistent_and_nan_packets():
    with pytest.raises(ValueError, match="at least 1044"):
        parse_state(pack_state(812))
    packet = bytearray(pack_state(1116))
    packet[:4] = struct.pack(">i", 1108)
    with pytest.raises(ValueError, match="header says 1108"):
        parse_state(bytes(packet))
    with pytest.raises(ValueError, match="NaN"):
        parse_state(pack_state(1116, q_actual=[0, 0, np.nan, 0, 0, 0]))


@pytest.mark.parametrize("field", ["robot_mode", "safety_mode"])
@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan, 7.5, 1e300])
def test_parse_state_rejects_modes_that_are_not_whole_numbers(field, value):
    with pytest.raises(ValueError, match=field.replace("_", " ")):
        parse_state(pack_state(1116, **{field: value}))


def test_split_packets_handles_fragmented_and_coalesced_streams():
    packets = [pack_state(n, time=float(i)) for i, n in enumerate([1044, 1116, 1060, 1108, 1500])]
    stream = b"".join(packets)
    buf = bytearray(stream + stream[:10])  # several packets in one recv, and a piece of the next
    assert split_packets(buf) == packets
    assert buf == stream[:10]
    buf, got = bytearray(), []
    for byte in stream:  # one byte per recv
        buf.append(byte)
        got += split_packets(buf)
    assert got == packets and not buf
    with pytest.raises(ValueError, match="30003"):
        split_packets(bytearray(struct.pack(">i", 55) + bytes(60)))  # e.g. the primary interface


@pytest.mark.parametrize("length, fake_kw", [(1044, dict(fragment=True)), (1060, dict(coalesce=3)),
                                             (1108, dict(fragment=True)), (1116, dict(hz=500, coalesce=4)),
                                             (1500, dict(fragment=True, coalesce=2))])
def test_driver_reads_fragmented_and_coalesced_streams(make, length, fake_kw):
    fake, arm = make(length=length, **fake_kw)
    first, second = arm.observe(), arm.observe()
    np.testing.assert_array_equal(first.joints, Q0)
    np.testing.assert_allclose(first.tcp, tcp_pose(Q0))
    assert second.time > first.time > 0
    np.testing.assert_array_equal(arm.state.q_target, Q0)
    np.testing.assert_array_equal(arm.state.tool_vector, np.arange(6) * 0.1)
    assert first.images.shape == (0, 0, 0, 3) and first.images.dtype == np.uint8


# ---- streaming ----------------------------------------------------------------------------------


@pytest.mark.parametrize("control_hz, rows, ticks", [(25, 5, 25), (10, 1, 13)])
def test_step_streams_servoj_at_the_servo_rate_and_reaches_the_target(make, control_hz, rows, ticks):
    fake, arm = make(arm=dict(control_hz=control_hz))
    duration = rows / control_hz
    move = np.array([0.03, -0.02, 0.015, 0.01, -0.025, 0.02]) * duration / 0.1  # below 0.5 rad/s
    targets = Q0 + np.arange(1, rows + 1)[:, None] / rows * move
    start = time.monotonic()
    obs = arm.step(chunk_of(targets))
    elapsed = time.monotonic() - start

    log = fake.servoj_log()
    assert len(log) == ticks  # ceil(rows * servo_hz / control_hz): 12.5 ticks per row round up
    assert fake.malformed == []
    assert all((t, lookahead, gain) == (0.008, 0.1, 300.0) for _, _, t, lookahead, gain in log)
    stamps = np.array([entry[0] for entry in log])
    assert 0.7 * (ticks - 1) * SERVO_PERIOD < stamps[-1] - stamps[0] < 1.3 * (ticks - 1) * SERVO_PERIOD
    assert 0.7 * ticks * SERVO_PERIOD < elapsed < 1.3 * ticks * SERVO_PERIOD + 0.02
    for r in range(rows):  # each row's target is commanded at the end of its 1 / control_hz
        tick = (r + 1) * 125 / control_hz - 1
        if tick == int(tick):
            np.testing.assert_allclose(log[int(tick)][1], targets[r], atol=1e-9)
    np.testing.assert_allclose(log[-1][1], targets[-1], atol=1e-9)
    assert arm.clamp_count == 0
    assert wait_for(lambda: np.allclose(fake.q, targets[-1], atol=1e-9))
    np.testing.assert_allclose(obs.joints, targets[-1], atol=2 * MAX_STEP)


def test_unsafe_chunk_is_clamped_to_joint_limits_and_speed_on_the_wire(make):
    q0 = Q0.copy()
    q0[2] = np.pi - 0.01  # the elbow near its limit
    fake, arm = make(q0=q0, arm=dict(control_hz=25))
    jump = q0.copy()
    jump[0] += 1.0  # 1 rad in one 40 ms row: 25 rad/s
    jump[2] = 4.0  # past the elbow's limit
    start = time.monotonic()
    arm.step(chunk_of([jump] * 3))
    arm.step(chunk_of([jump] * 3))  # straight after: the stream continues from the last command
    elapsed = time.monotonic() - start

    qs = np.array([q for _, q, *_ in fake.servoj_log()])
    assert len(qs) == 30
    steps = np.abs(np.diff(np.vstack([q0, qs]), axis=0))
    assert steps.max() <= MAX_STEP + 1e-9
    assert np.all(qs >= JOINT_LIMITS[:, 0] - 1e-9) and np.all(qs <= JOINT_LIMITS[:, 1] + 1e-9)
    np.testing.assert_allclose(qs[:, 0], q0[0] + MAX_STEP * np.arange(1, 31), atol=1e-9)  # at the limit
    np.testing.assert_allclose(qs[-1, 2], np.pi, atol=1e-9)
    assert arm.clamp_count > 0
    assert elapsed < 1.3 * 2 * 0.12 + 0.05  # the chunks keep their duration; the arm arrives late


def test_after_a_pause_the_stream_resumes_from_the_measured_pose(make):
    fake, arm = make(speed=0.1, arm=dict(control_hz=25, watchdog=0.05))  # an arm slower than its command
    target = Q0.copy()
    target[0] += 0.08
    arm.step(chunk_of([target] * 5))
    last_command = fake.servoj_log()[-1][1]
    time.sleep(0.15)  # longer than the watchdog: the servoj stream has ended and the arm stopped
    resting = fake.q.copy()
    assert abs(resting[0] - last_command[0]) > 10 * MAX_STEP
    n = len(fake.servoj_log())
    arm.step(chunk_of([target] * 5))
    first = fake.servoj_log()[n][1]
    assert np.abs(first - resting).max() <= MAX_STEP + 1e-9


# ---- safety -------------------------------------------------------------------------------------


def test_protective_stop_mid_chunk_raises_stops_and_refuses_more(make):
    fake, arm = make(arm=dict(control_hz=25))
    fake.on_servoj(10, "protective_stop")
    target = Q0 + 0.05
    start = time.monotonic()
    with pytest.raises(SafetyStop, match="PROTECTIVE_STOP"):
        arm.step(chunk_of(np.linspace(Q0, target, 11)[1:]))  # 50 ticks, 0.4 s
    assert time.monotonic() - start < 0.3
    assert wait_for(lambda: any(line.startswith("stopj(") for line in lines_after(fake, fake.event_index)))
    assert sum(line.startswith("servoj(") for line in lines_after(fake, fake.event_index)) <= 1
    n = len(fake.lines)
    with pytest.raises(SafetyStop, match="never unlocks"):
        arm.step(chunk_of(target))
    time.sleep(0.02)
    assert not any(line.startswith(("servoj(", "movej(")) for line in lines_after(fake, n))
    assert not np.allclose(fake.q, target, atol=0.01)


@pytest.mark.parametrize("robot_mode, safety_mode, error, name", [
    (5, 1, UR5Error, "IDLE"), (7, 3, SafetyStop, "PROTECTIVE_STOP"), (7, 2, SafetyStop, "REDUCED"),
    (3, 7, SafetyStop, "ROBOT_EMERGENCY_STOP")])
def test_nothing_is_commanded_unless_running_and_normal(make, robot_mode, safety_mode, error, name):
    fake, arm = make()
    fake.robot_mode, fake.safety_mode = robot_mode, safety_mode
    with pytest.raises(error, match=name):
        arm.step(chunk_of(Q0 + 0.01))
    with pytest.raises(error, match=name):
        arm.reset(q=Q0 + 0.01)
    time.sleep(0.02)
    assert not any(line.startswith(("servoj(", "movej(", "sec ")) for _, line in fake.lines)
    assert arm.observe().joints.shape == (6,)  # the state stays readable


def test_a_stalled_stream_trips_the_watchdog(make):
    fake, arm = make(arm=dict(control_hz=25, watchdog=0.05))
    fake.on_servoj(5, "stall")
    start = time.monotonic()
    with pytest.raises(WatchdogTimeout, match="no state packet"):
        arm.step(chunk_of(np.linspace(Q0, Q0 + 0.05, 11)[1:]))
    assert time.monotonic() - start < 0.3
    after = lines_after(fake, fake.event_index)
    assert sum(line.startswith("servoj(") for line in after) <= 0.05 * 125 + 2
    assert wait_for(lambda: any(line.startswith("stopj(") for line in lines_after(fake, fake.event_index)))
    with pytest.raises(WatchdogTimeout):
        arm.observe()


def test_a_dropped_connection_raises_and_nothing_more_is_sent(make):
    fake, arm = make(arm=dict(control_hz=25))
    fake.on_servoj(5, "drop")
    with pytest.raises(ConnectionLost, match="closed the connection"):
        arm.step(chunk_of(np.linspace(Q0, Q0 + 0.05, 11)[1:]))
    with pytest.raises(ConnectionLost):
        arm.step(chunk_of(Q0))
    with pytest.raises(ConnectionLost):
        arm.observe()
    arm.close()
    fake._thread.join(timeout=1.0)  # the fake logs until it sees the driver's end of the stream
    after = lines_after(fake, fake.event_index)
    assert sum(line.startswith("servoj(") for line in after) <= 1
    assert not any(line.startswith("stopj(") for line in after)


def test_a_bad_state_packet_raises_a_clear_error_and_stops(make):
    fake, arm = make(arm=dict(control_hz=25))  # a 0.5 s watchdog: the error must not wait for it
    fake.on_servoj(5, "inf_robot_mode")
    start = time.monotonic()
    with pytest.raises(UR5Error, match="bad state packet.*robot mode inf") as raised:
        arm.step(chunk_of(np.linspace(Q0, Q0 + 0.05, 11)[1:]))
    assert not isinstance(raised.value, WatchdogTimeout)
    assert time.monotonic() - start < 0.3
    assert wait_for(lambda: any(line.startswith("stopj(") for line in lines_after(fake, fake.event_index)))
    assert sum(line.startswith("servoj(") for line in lines_after(fake, fake.event_index)) <= 2
    with pytest.raises(UR5Error, match="bad state packet"):
        arm.observe()


def test_a_blocked_arm_trips_the_following_error(make):
    fake, arm = make(speed=0.0, arm=dict(control_hz=25))  # the arm does not move at all
    target = Q0.copy()
    target[2] += 0.24  # 0.0032 rad per servo tick, below the speed limit
    with pytest.raises(FollowingError, match=r"elbow is 0\.1024 rad .*max_following_error 0\.1 rad"):
        arm.step(chunk_of(np.linspace(Q0, target, 16)[1:]))  # 75 ticks
    # The check before tick 32 finds the last command 32 * 0.0032 rad ahead: it is not sent.
    log = fake.servoj_log()
    assert len(log) == 32
    np.testing.assert_allclose(log[-1][1], Q0 + [0, 0, 0.1024, 0, 0, 0], atol=1e-9)
    assert wait_for(lambda: fake.lines[-1][1].startswith("stopj("))


def test_workspace_box_refuses_chunks_and_goals_that_leave_it(make):
    p = forward_kinematics(Q0)[:3, 3]
    fake, arm = make(arm=dict(control_hz=25, workspace=[p - 0.05, p + 0.05]))
    away = Q0.copy()
    away[1] += 0.3  # the shoulder swings tool0 by decimetres
    with pytest.raises(ValueError, match="chunk takes tool0 .* outside the workspace"):
        arm.step(chunk_of(np.linspace(Q0, away, 21)[1:]))
    with pytest.raises(ValueError, match="q takes tool0"):
        arm.reset(q=away)
    assert fake.servoj_log() == []
    arm.step(chunk_of(Q0 + 0.005))
    assert len(fake.servoj_log()) == 5


# ---- gripper, images, reset, lifecycle --------------------------------------------------------


def test_gripper_fn_runs_only_when_the_command_crosses_one_half(make):
    calls = []
    fake, arm = make(arm=dict(control_hz=25, gripper_fn=calls.append))
    obs = arm.step(chunk_of([Q0] * 6, gripper=[0.0, 0.2, 0.9, 1.0, 0.4, 0.6]))
    assert calls == [False, True, False, True]
    assert obs.gripper == 1.0
    assert fake.tool_out is None  # a site gripper replaces the tool output


def test_default_gripper_sets_the_tool_output_without_breaking_the_stream(make):
    fake, arm = make(arm=dict(control_hz=25))
    arm.step(chunk_of([Q0] * 3, gripper=[1.0, 1.0, 0.0]))
    lines = [line for _, line in fake.lines]
    outs = [i for i, line in enumerate(lines) if "set_tool_digital_out" in line]
    assert [lines[i] for i in outs] == ["  set_tool_digital_out(0, True)", "  set_tool_digital_out(0, False)"]
    servoj_before = [sum(line.startswith("servoj(") for line in lines[:i]) for i in outs]
    assert servoj_before == [1, 11]  # with the first tick of row 0 and of row 2
    assert fake.malformed == [] and fake.tool_out is False


def test_observe_returns_the_site_cameras(make):
    images = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    _, arm = make(arm=dict(image_fn=lambda: images))
    np.testing.assert_array_equal(arm.observe().images, images)
    _, bad = make(arm=dict(image_fn=lambda: np.zeros((8, 8, 3))))
    with pytest.raises(ValueError, match="image_fn"):
        bad.observe()


def test_reset_moves_to_home_opens_the_gripper_and_waits(make):
    home = Q0 + np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05])
    fake, arm = make(arm=dict(home=home))
    start = time.monotonic()
    obs = arm.reset(seed=3)
    assert time.monotonic() - start > 0.8 * 0.05 / 0.5  # the fake moves at the movej speed
    assert [line for _, line in fake.lines if line.startswith("movej(")] == [
        "movej([" + ", ".join(f"{v:.10f}" for v in home) + "], a=1.0, v=0.5)"]
    assert fake.tool_out is False and obs.gripper == 0.0
    np.testing.assert_allclose(obs.joints, home, atol=0.01)
    with pytest.raises(ValueError, match="JOINT_LIMITS"):
        arm.reset(q=[0, 0, 4.0, 0, 0, 0])
    _, homeless = make()
    with pytest.raises(ValueError, match="home"):
        homeless.reset()


def test_reset_times_out_and_stops(make):
    fake, arm = make(speed=0.0)  # an arm that never gets there
    with pytest.raises(UR5Error, match="did not reach"):
        arm.reset(q=Q0 + 0.1, timeout=0.1)
    assert wait_for(lambda: fake.lines and fake.lines[-1][1].startswith("stopj("))


def test_close_sends_stopj_once_and_releases_everything():
    fake = FakeURController(Q0)
    try:
        with UR5Socket("127.0.0.1", fake.port) as arm:
            assert arm.watchdog == pytest.approx(5 / 125)  # the default: five servo periods
            arm.observe()
            reader = arm._reader
        arm.close()  # a second close does nothing
        fake._thread.join(timeout=1.0)
        assert [line for _, line in fake.lines] == ["stopj(2.0)"]
        assert not reader.is_alive()
        with pytest.raises(UR5Error, match="closed"):
            arm.step(chunk_of(Q0))
        ref = weakref.ref(arm)
        del arm
        gc.collect()
        assert ref() is None  # neither the exit hook nor the reader keeps it alive
    finally:
        fake.close()


def test_interpreter_exit_sends_stopj():
    fake = FakeURController(Q0)
    try:
        script = f"import {UR5Socket.__module__} as m; arm = m.UR5Socket('127.0.0.1', {fake.port}); arm.observe()"
        subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[1], check=True, timeout=30)
        fake._thread.join(timeout=1.0)
        assert [line for _, line in fake.lines] == ["stopj(2.0)"]
    finally:
        fake.close()


def test_connection_problems_are_reported_clearly():
    unused = socket.create_server(("127.0.0.1", 0))
    port = unused.getsockname()[1]
    unused.close()
    with pytest.raises(UR5Error, match="cannot connect"):
        UR5Socket("127.0.0.1", port)
    silent = FakeURController(Q0)
    silent.streaming = False
    try:
        with pytest.raises(UR5Error, match="no real-time state"):
            UR5Socket("127.0.0.1", silent.port, connect_timeout=0.1)
    finally:
        silent.close()
    other = socket.create_server(("127.0.0.1", 0))  # a peer that speaks another protocol
    threading.Thread(target=lambda: other.accept()[0].sendall(struct.pack(">i", 55) + bytes(51)),
                     daemon=True).start()
    try:
        with pytest.raises(UR5Error, match="does not speak the real-time interface"):
            UR5Socket("127.0.0.1", other.getsockname()[1], connect_timeout=1.0)
    finally:
        other.close()


@pytest.mark.parametrize("kw, name", [
    (dict(servo_hz=0), "servo_hz"), (dict(servo_hz=1000), "servo_hz"), (dict(control_hz=200), "control_hz"),
    (dict(max_joint_speed=4.0), "max_joint_speed"), (dict(max_joint_speed=0), "max_joint_speed"),
    (dict(lookahead_time=0.5), "lookahead_time"), (dict(gain=50), "gain"), (dict(watchdog=0), "watchdog"),
    (dict(workspace=[[0, 0, 0], [1, 1]]), "workspace"), (dict(home=[0, 0, 4.0, 0, 0, 0]), "home"),
    (dict(max_following_error=0), "max_following_error"),
    (dict(max_joint_speed=1.0), "max_following_error"),  # servoj lags 0.116 rad at 1 rad/s: above 0.1
    (dict(max_following_error=0.05), r"max_following_error.*0\.058 rad")])
def test_bad_settings_are_refused_before_connecting(kw, name):
    with pytest.raises(ValueError, match=name):
        UR5Socket("127.0.0.1", 9, **kw)  # nothing listens on port 9: the check comes first


@pytest.mark.parametrize("bad, error", [(np.zeros((3, 6)), ValueError), (np.ones((3, 7), bool), TypeError),
                                        (np.ones((3, 7), complex), TypeError), ([["0.1"] * 7] * 3, TypeError)])
def test_bad_chunk_commands_nothing(make, bad, error):
    fake, arm = make()
    with pytest.raises(error, match="chunk"):
        arm.step(bad)
    assert fake.servoj_log() == []


def test_the_driver_imports_without_mujoco():
    # A real-arm user needs the standard library and numpy only.
    script = ("import sys; sys.modules['mujoco'] = None\n"
              "import ur5\n"
              "assert ur5.UR5Socket and ur5.forward_kinematics(ur5.HOME).shape == (4, 4)\n"
              "try:\n    ur5.UR5Sim('laptop')\nexcept ImportError as e:\n    assert 'mujoco' in str(e)\n"
              "else:\n    raise SystemExit('UR5Sim without mujoco should raise ImportError')\n")
    subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[1], check=True, timeout=60)
