"""The robot: a UR5 (CB3) in MuJoCo with the paper's four tasks, or a real UR5 over TCP.

Paper section: Experiments / Experimental Setup (the UR5 and its tasks: laptop, duck, pusht, cup).

Both back ends share one interface: ``reset() / observe() / step(chunk) -> Observation`` where a
chunk is ``[K, 7]`` = six absolute joint targets (rad) plus a gripper command in [0, 1].
This module imports nothing from the project: the rollout uses its kinematics only.

Importing it has no side effects and needs only the standard library and numpy. ``UR5Sim`` imports
mujoco when the first one is made (and only then defaults ``MUJOCO_GL=egl`` and
``LP_NUM_THREADS=0``); ``UR5Socket`` (a real UR5 or URSim over the real-time interface, port 30003)
never needs it. Safety for the real arm lives in ``UR5Socket``, not in the caller: every commanded q
is clamped to ``JOINT_LIMITS`` and to ``max_joint_speed / servo_hz`` rad per servo tick; an
optional box bounds the ``tool0`` position; nothing is commanded unless the robot is RUNNING with
safety mode NORMAL; a safety stop, a stalled state stream, a state packet it cannot read, an arm
that falls behind its command or a dropped connection during motion raises and commands no further
motion; ``stopj`` goes out on ``close()``, on any exception inside ``step`` or ``reset``, and at
interpreter exit. A protective stop is never unlocked from here: a person clears it on the teach
pendant. Errors: ``UR5Error`` (base; robot not RUNNING, not a real-time stream, a bad state
packet, reset timeout), ``SafetyStop`` (safety mode not NORMAL), ``FollowingError`` (a joint more
than ``max_following_error`` from its command), ``WatchdogTimeout`` (no state packet for longer
than ``watchdog`` s), ``ConnectionLost``.
"""
from __future__ import annotations

import atexit
import contextlib
import functools
import importlib.util
import os
import socket
import struct
import threading
import time
import weakref
import zipfile
from dataclasses import dataclass

import numpy as np


# --------------------------------------------------------------------------------------------
# The interface both back ends share.
# --------------------------------------------------------------------------------------------

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# The controller allows +-2 pi on every joint; the elbow is kept to +-pi because beyond it the
# forearm folds through the upper arm.
JOINT_LIMITS = np.array([[-2 * np.pi, 2 * np.pi]] * 2 + [[-np.pi, np.pi]] + [[-2 * np.pi, 2 * np.pi]] * 3)
MAX_JOINT_SPEED = np.pi  # rad/s, the UR5's 180 deg/s

TASKS = ("laptop", "duck", "pusht", "cup")
CAMERAS = ("front", "wrist", "side")
CHUNK = 8  # control steps per action chunk: max_chunks counts these
DEMOS = {"laptop": 40, "duck": 200, "pusht": 150, "cup": 100}  # the paper's demonstration counts


@dataclass
class Observation:
    """One observation: ``images`` uint8 ``[V, H, W, 3]`` in camera order, ``joints`` ``[6]`` (rad),
    ``gripper`` in [0, 1], ``tcp`` ``[6]`` (tool0 position + rotation vector), ``time`` (s)."""

    images: np.ndarray
    joints: np.ndarray
    gripper: float
    tcp: np.ndarray
    time: float


def check_chunk(chunk) -> np.ndarray:
    """A chunk as float64 ``[K, 7]``. Anything but an integer or floating array (bool, complex,
    strings, objects) raises TypeError; a wrong shape, NaN or Inf raises ValueError; both before
    anything moves."""
    try:
        arr = np.asarray(chunk)
    except ValueError as e:  # ragged rows
        raise ValueError(f"chunk must have shape [K, 7] (6 joint targets in rad + gripper): {e}") from e
    # bool is not an integer type to numpy; a string or complex chunk would otherwise be coerced.
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"chunk must hold real numbers (an integer or floating array), got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7 or arr.shape[0] < 1:
        raise ValueError(f"chunk must have shape [K, 7] (6 joint targets in rad + gripper), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("chunk contains NaN or Inf; nothing was commanded")
    return arr


def limit_targets(q_start, targets, max_step: float):
    """Clamp joint targets ``[K, 6]`` to JOINT_LIMITS and to ``max_step`` rad per row from the
    previous row (starting at ``q_start``). Returns (safe targets, number of clamped values)."""
    q = np.asarray(q_start, dtype=np.float64).copy()
    targets = np.asarray(targets, dtype=np.float64)
    out = np.empty_like(targets)
    clamped = 0
    for k, row in enumerate(targets):
        safe = np.clip(row, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        safe = np.clip(safe, q - max_step, q + max_step)
        clamped += int(np.count_nonzero(np.abs(safe - row) > 1e-12))
        out[k] = q = safe
    return out, clamped


# --------------------------------------------------------------------------------------------
# Kinematics shared by the simulator, the real-arm driver and the rollout's T_a.
# --------------------------------------------------------------------------------------------

# Standard UR5 (CB3) Denavit-Hartenberg table: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])


def _as_joints(q, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 0 or q.shape[-1] != 6:
        raise ValueError(f"{name} must have shape [..., 6] (six joint angles in rad), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} contains NaN or Inf")
    return q


def forward_kinematics(q) -> np.ndarray:
    """Pose of ``tool0`` in the base frame from the DH table: ``[..., 6] -> [..., 4, 4]``."""
    q = _as_joints(q)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i in range(6):
        ct, st = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        A = np.zeros(q.shape[:-1] + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = ct, -st * ca, st * sa, DH_A[i] * ct
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st, ct * ca, -ct * sa, DH_A[i] * st
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, DH_D[i]
        A[..., 3, 3] = 1.0
        T = T @ A
    return T


def matrix_to_rotvec(R) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to rotation vectors ``[..., 3]`` (axis * angle, angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(angle)
    # Away from pi the skew part gives the axis; near pi it vanishes and the diagonal gives it.
    small = sin < 1e-6
    scale = np.where(small, 0.5, angle / (2.0 * np.where(small, 1.0, sin)))
    rv = w * scale[..., None]
    near_pi = small & (cos < 0)
    if np.any(near_pi):
        # At angle pi, (R + I) / 2 = a a^T: its largest column, normalised, is the axis.
        B = (R[near_pi] + np.eye(3)) / 2.0
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), -1)
        axis = B[np.arange(len(B)), :, k]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        rv[near_pi] = axis * angle[near_pi][..., None]
    return rv


def rotvec_to_matrix(rv) -> np.ndarray:
    """Rotation vectors ``[..., 3]`` to matrices ``[..., 3, 3]`` (Rodrigues)."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1)
    axis = rv / np.where(angle > 1e-12, angle, 1.0)[..., None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    K = np.zeros(rv.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -z, y, -x
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = z, -y, x
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def tcp_pose(q) -> np.ndarray:
    """``tool0`` as ``[..., 6]`` = position (m) + rotation vector, the layout of UR's tool_vector."""
    T = forward_kinematics(q)
    return np.concatenate([T[..., :3, 3], matrix_to_rotvec(T[..., :3, :3])], -1)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _quat_mul(a, b) -> np.ndarray:
    """The Hamilton product ``a b`` of quaternions (w, x, y, z): rotation ``b``, then ``a``."""
    (w1, x1, y1, z1), (w2, x2, y2, z2) = a, b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------
# The MuJoCo simulator: robot, scene and control.
# --------------------------------------------------------------------------------------------

TIMESTEP = 0.005  # s of physics per mj_step (20 per control step at 10 Hz)
FINGER_TRAVEL = 0.05  # m per finger: the gripper opens 10 cm (the biggest cup) and closes to 0
PINCH = 0.10  # m from tool0 along the tool axis to the point between the finger pads
# Tool pointing straight down with its y axis (the finger slide axis) along world x: the experts'
# reference orientation; the gripper is symmetric, so yaw about world z only matters modulo pi.
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Tool down, tool0 at (-0.32, 0, 0.40): above the robot side of the workspace, clear of every scene.
HOME = np.array([-0.3481, -2.0236, 1.9956, -1.5428, -1.5708, -0.3481])
# UR5 joint torque ratings (N m): size-3 joints for base, shoulder, elbow; size-1 for the wrists.
TORQUE_LIMITS = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
GRIP_RATE = 2.0  # gripper closure per s: each finger moves at most 10 cm/s (Robotiq 2F-85: 2..15)
# Share of the setpoint's velocity fed forward to the servos. All of it leaves no lag but makes a
# joint that starts from rest overshoot the ramp's speed by ~30% while it catches up; 0.8 lags by
# a hundredth of a second. A full-speed start from rest still overshoots MAX_JOINT_SPEED by up to
# 13% for a moment (the shoulder, held back by its torque limit, catches up).
FEED_FORWARD = 0.8
SPEED = 0.25  # m/s of the experts' free motions
YAW_RATE = 1.5  # rad/s of the experts' wrist turns


@functools.cache
def _mujoco():
    """The mujoco module, imported on first use with the process settings the simulator needs."""
    # Headless rendering (Mesa/EGL) unless the caller chose a backend; must precede the mujoco import.
    os.environ.setdefault("MUJOCO_GL", "egl")
    # At 64x64, Mesa llvmpipe's rasteriser threads cost more to synchronise than they save: drawing
    # inline cuts the time per frame by ~40% on a 2-core CPU.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    # triton must be loaded before the first renderer. On Mesa's EGL, creating a renderer dlopens
    # swrast_dri.so with RTLD_GLOBAL, which puts the system's libLLVM (15 on Debian) into the
    # process's global symbol scope. libtriton.so links its own, newer LLVM statically and exports
    # those symbols unversioned, so a triton loaded afterwards (torch imports it lazily, e.g. in
    # torch.optim.AdamW via torch._dynamo) gets its references bound to LLVM 15's definitions (the
    # global scope is searched first) and its static initialisers segfault on LLVM 15's objects.
    # Loaded first, libtriton binds to itself, and Mesa's later libraries cannot interpose.
    with contextlib.suppress(Exception):  # a broken triton install: nothing of it to protect
        if importlib.util.find_spec("triton") is not None:
            import triton  # noqa: F401
    try:
        import mujoco
    except ImportError as e:
        raise ImportError("UR5Sim needs MuJoCo: pip install mujoco") from e
    return mujoco


class UR5Sim:
    """The simulated UR5 with one task's scene (``task`` in TASKS, ``cameras`` from CAMERAS).

    ``step(chunk)`` holds each row of a ``[K, 7]`` chunk for ``1 / control_hz`` s. Safety, as the
    real arm needs it: each joint target is clamped to JOINT_LIMITS and to MAX_JOINT_SPEED /
    control_hz from the previous commanded target (at reset: the home joints), and the gripper
    command to [0, 1]; ``clamp_count`` counts the clamped values since ``reset`` and
    ``last_command`` holds the rows actually commanded. Within a control period the joint setpoints
    ramp linearly from the previous target to the new one (as UR's servoj interpolates), so they
    never exceed the max speed, and the fingers close at the gripper's own speed (GRIP_RATE).
    Stepping a chunk at once or row by row is the same. Everything observed after a step (joints,
    ``tcp``, images, body poses, contacts) is of the same instant.

    Attributes: ``task``, ``instruction``, ``cameras``, ``image_size``, ``control_hz``, ``dt``,
    ``max_chunks`` (the time limit in chunks of CHUNK steps), ``home``, ``seed`` (of the last reset),
    ``clamp_count``, ``last_command``; ``model`` and ``data`` are the MuJoCo state (privileged).

    The scene API that the tasks and their experts use (world frame, current state): ``tip()``,
    ``tcp()``, ``gripper_state()``, ``body_pos``, ``body_yaw``, ``touching``, ``joint_qpos``; for
    resets ``set_free_body`` and ``set_joint_qpos``; for planning ``ik``, ``plan``, ``grip_yaw`` and
    ``simulate_on_copy``. ``get_state()`` and ``set_state(snapshot)`` save and restore an episode, so
    that many rollouts can branch from one reset and be stepped interleaved on one simulator.
    """

    def __init__(self, task: str, image_size: int = 64, cameras=("front", "wrist"), control_hz: float = 10,
                 seed: int | None = None):
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        if isinstance(cameras, str):
            raise ValueError(f"cameras must be a sequence of names from {CAMERAS}, got the string {cameras!r}")
        cameras = tuple(cameras)
        if not cameras or any(c not in CAMERAS for c in cameras):
            raise ValueError(f"cameras must be a non-empty sequence of names from {CAMERAS}, got {cameras}")
        if not isinstance(image_size, (int, np.integer)) or not 8 <= image_size <= 1024:
            raise ValueError(f"image_size must be an int in [8, 1024], got {image_size!r}")
        substeps = round(1.0 / (control_hz * TIMESTEP)) if control_hz > 0 else 0
        if substeps < 1 or abs(substeps * TIMESTEP * control_hz - 1.0) > 1e-6:
            raise ValueError(f"control_hz must divide the physics rate {1 / TIMESTEP:g} Hz, got {control_hz!r}")
        mujoco = _mujoco()
        self.task, self.cameras, self.image_size = task, cameras, int(image_size)
        self.control_hz, self._substeps = float(control_hz), substeps
        self.dt = 1.0 / self.control_hz
        self._task = _TASK_TYPES[task]()
        self.max_chunks = self._task.max_chunks
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(self._task.xml(), self.image_size))
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # the experts' IK; never the episode
        self._copy = mujoco.MjData(self.model)  # where simulate_on_copy runs
        m = self.model
        self._arm_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._arm_v = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._finger_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("finger_left", "finger_right")])
        self._tool0 = m.site("tool0").id
        self._pinch = m.site("pinch").id
        self._finger_bodies = {m.body(n).id for n in ("finger_left", "finger_right")}
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._state_size = mujoco.mj_stateSize(m, self._state_spec)
        self._renderer = mujoco.Renderer(m, self.image_size, self.image_size)
        self._seeds = np.random.default_rng(seed)
        self.home = HOME.copy()
        self.reset()

    # -- episode -----------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> Observation:
        """A fresh randomised scene from ``seed`` (same seed, same state); None draws the next seed
        from the constructor's seed."""
        if seed is None:
            seed = int(self._seeds.integers(2**31))
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
        mujoco = _mujoco()
        self.seed = int(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_q] = self.home
        self._target = np.append(self.home, 0.0)
        d.ctrl[:] = self._ctrl(self._target)
        self.instruction = self._task.reset(self, np.random.default_rng(self.seed))
        mujoco.mj_forward(m, d)
        self.clamp_count = 0
        self.last_command = self._target[None].copy()
        return self.observe()

    def observe(self) -> Observation:
        d = self.data
        images = np.empty((len(self.cameras), self.image_size, self.image_size, 3), np.uint8)
        for v, cam in enumerate(self.cameras):
            self._renderer.update_scene(d, camera=cam)
            self._renderer.render(out=images[v])
        return Observation(images=images, joints=d.qpos[self._arm_q].copy(), gripper=self.gripper_state(),
                           tcp=self.tcp(), time=float(d.time))

    def step(self, chunk) -> Observation:
        self.last_command, clamped = self._safe(check_chunk(chunk), self._target[:6])
        self.clamp_count += clamped
        self._target = self._physics(self.data, self._target, self.last_command)
        # mj_step computes positions, contacts and camera poses before it integrates, so they lag
        # qpos by a substep; this brings them to qpos. The trajectory does not change: the next
        # mj_step recomputes the same forward dynamics.
        _mujoco().mj_forward(self.model, self.data)
        return self.observe()

    def success(self) -> bool:
        return bool(self._task.success(self))

    def success_parts(self) -> dict:
        """The quantities ``success()`` tests (bools, ints and floats), to tell one failure from
        another. ``success()`` itself stops at the first test that fails (it runs every control
        step; the duck's and cup's contact tests cost more than the rest), so this is for episode
        ends, not for every step."""
        return self._task.success_parts(self)

    def expert_chunk(self, horizon: int = CHUNK) -> np.ndarray:
        """The scripted expert's next ``[horizon, 7]`` chunk from the current state (privileged)."""
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        tips, grips, yaw = self._task.expert(self)
        rows = self.plan(tips[:horizon], yaw, grips[:horizon])
        return rows[np.minimum(np.arange(horizon), len(rows) - 1)]  # a plan that ends early holds its end

    def get_state(self) -> _Snapshot:
        """An opaque snapshot of everything this episode's future depends on: the physics (MuJoCo's
        mjSTATE_INTEGRATION: time, positions, velocities, controls, the solver's warm start), the
        body placements a reset chose in the model, the commanded target, ``clamp_count``,
        ``last_command``, ``seed``, ``instruction`` and the task's per-reset values. The sequence
        of seeds that ``reset()`` draws is not part of it."""
        physics = np.empty(self._state_size)
        _mujoco().mj_getState(self.model, self.data, physics, self._state_spec)
        return _Snapshot(self.task, physics, self.model.body_pos.copy(), self._target.copy(), self.clamp_count,
                         self.last_command.copy(), self.seed, self.instruction, dict(vars(self._task)))

    def set_state(self, snapshot: _Snapshot) -> None:
        """Continue from ``snapshot`` (from ``get_state`` of a simulator of the same task): every
        later ``step``, ``observe``, ``success`` and ``expert_chunk`` is exactly what it would have
        been from the moment it was taken. A snapshot can be restored any number of times."""
        if not isinstance(snapshot, _Snapshot):
            raise TypeError(f"snapshot must come from UR5Sim.get_state, got {type(snapshot).__name__}")
        if snapshot.task != self.task:
            raise ValueError(f"snapshot is of the {snapshot.task!r} task, this simulator runs {self.task!r}")
        mujoco = _mujoco()
        self.model.body_pos[:] = snapshot.body_pos
        mujoco.mj_setState(self.model, self.data, snapshot.physics, self._state_spec)
        mujoco.mj_forward(self.model, self.data)
        self._target, self.last_command = snapshot.target.copy(), snapshot.last_command.copy()
        self.clamp_count, self.seed, self.instruction = snapshot.clamp_count, snapshot.seed, snapshot.instruction
        vars(self._task).update(snapshot.task_values)

    def set_visual_quality(self, *, shadowsize: int, offsamples: int, numslices: int, numstacks: int) -> None:
        """Render from now on with these MuJoCo ``<visual><quality>`` settings (a new renderer).
        The scene's own are cheap on a CPU: no shadow map, no multisampling, 12 slices, 6 stacks."""
        settings = dict(shadowsize=shadowsize, offsamples=offsamples, numslices=numslices, numstacks=numstacks)
        for key, value in settings.items():
            if not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{key} must be a non-negative int, got {value!r}")
            setattr(self.model.vis.quality, key, int(value))
        self._renderer.close()  # its GL buffers were sized for the old settings
        self._renderer = _mujoco().Renderer(self.model, self.image_size, self.image_size)

    def _safe(self, rows: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, int]:
        """Checked chunk ``rows`` as commanded after joint targets ``q``: joints clamped to the limits
        and the speed, gripper to [0, 1]. Returns (safe rows, number of clamped values)."""
        joints, clamped = limit_targets(q, rows[:, :6], MAX_JOINT_SPEED / self.control_hz)
        grip = np.clip(rows[:, 6], 0.0, 1.0)
        return np.column_stack([joints, grip]), clamped + int(np.count_nonzero(grip != rows[:, 6]))

    def _physics(self, d, target: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Physics for safe ``rows`` on MjData ``d`` (the episode, or the copy planning runs on),
        ramping the setpoints from ``target`` (joints and finger setpoint); returns the new target."""
        mujoco = _mujoco()
        ramp = np.arange(1, self._substeps + 1)[:, None] / self._substeps
        for row in rows:
            # The fingers move at the gripper's own speed toward the commanded closure.
            grip = target[6] + np.clip(row[6] - target[6], -GRIP_RATE * self.dt, GRIP_RATE * self.dt)
            row = np.append(row[:6], grip)
            start, end = self._ctrl(target), self._ctrl(row)
            start[6:12] = end[6:12] = FEED_FORWARD * (row[:6] - target[:6]) * self.control_hz
            for ctrl in start + (end - start) * ramp:
                d.ctrl[:] = ctrl
                mujoco.mj_step(self.model, d)
            target = row
        return target

    @staticmethod
    def _ctrl(target: np.ndarray) -> np.ndarray:
        """Actuator controls for a resting target: joint setpoints, zero velocities, finger setpoints."""
        return np.concatenate([target[:6], np.zeros(6), [target[6] * FINGER_TRAVEL] * 2])

    # -- the scene, as tasks and experts read and set it -------------------------------------

    def tcp(self) -> np.ndarray:
        """``tool0`` as position + rotation vector (``Observation.tcp``)."""
        d = self.data
        return np.concatenate([d.site_xpos[self._tool0], matrix_to_rotvec(d.site_xmat[self._tool0].reshape(3, 3))])

    def gripper_state(self) -> float:
        """Measured finger closure in [0, 1] (0 open, 1 closed), the mean of both fingers."""
        return float(np.mean(self.data.qpos[self._finger_q]) / FINGER_TRAVEL)

    def tip(self) -> np.ndarray:
        """The pinch point between the finger pads, PINCH along the tool axis from tool0: ``[3]``."""
        return self.data.site_xpos[self._pinch].copy()

    def body_pos(self, name: str) -> np.ndarray:
        """Position ``[3]`` of body ``name``'s frame."""
        return self.data.xpos[self._body(name)].copy()

    def body_yaw(self, name: str) -> float:
        """Heading of body ``name``'s x axis about world z (rad)."""
        R = self.data.xmat[self._body(name)].reshape(3, 3)
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def touching(self, body: str) -> bool:
        """Whether a finger pad touches ``body``'s geoms."""
        d, m, b = self.data, self.model, self._body(body)
        for c in d.contact[:d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (b1 == b and b2 in self._finger_bodies) or (b2 == b and b1 in self._finger_bodies):
                return True
        return False

    def joint_qpos(self, name: str) -> float:
        """Position of the hinge (rad) or slide (m) joint ``name``, e.g. the laptop's lid."""
        return float(self.data.qpos[self._joint_adr(name)])

    def set_joint_qpos(self, name: str, value: float) -> None:
        """Set the hinge or slide joint ``name`` (for a reset; the observation follows at the next
        ``mj_forward``, which ``reset`` and ``step`` run)."""
        self.data.qpos[self._joint_adr(name)] = value

    def set_free_body(self, name: str, pos, yaw: float) -> None:
        """Place body ``name``, whose first joint is a free joint, at ``pos`` turned ``yaw`` about z
        (for a reset, like ``set_joint_qpos``)."""
        m, b = self.model, self._body(name)
        if m.body_jntnum[b] < 1 or m.jnt_type[m.body_jntadr[b]] != _mujoco().mjtJoint.mjJNT_FREE.value:
            raise ValueError(f"name must be a free body of the {self.task} scene, got {name!r}")
        adr = m.jnt_qposadr[m.body_jntadr[b]]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = _quat_yaw(yaw)

    def _body(self, name: str) -> int:
        if not isinstance(name, str):
            raise TypeError(f"name must be a body name (str), got {type(name).__name__}")
        try:
            return self.model.body(name).id
        except KeyError:
            raise ValueError(f"name must be a body of the {self.task} scene, got {name!r}") from None

    def _joint_adr(self, name: str) -> int:
        if not isinstance(name, str):
            raise TypeError(f"name must be a joint name (str), got {type(name).__name__}")
        m = self.model
        try:
            j = m.joint(name).id
        except KeyError:
            raise ValueError(f"name must be a joint of the {self.task} scene, got {name!r}") from None
        if m.jnt_type[j] not in (_mujoco().mjtJoint.mjJNT_HINGE.value, _mujoco().mjtJoint.mjJNT_SLIDE.value):
            raise ValueError(f"name must be a hinge or slide joint, got the {name!r} joint")
        return int(m.jnt_qposadr[j])

    # -- planning: the experts' inverse kinematics and look-ahead ----------------------------

    def grip_yaw(self, yaw: float) -> float:
        """``yaw`` shifted by a multiple of pi to the nearest of the tool's current yaw: the gripper
        is symmetric, so this avoids needless half turns of wrist_3."""
        M = self.data.site_xmat[self._tool0].reshape(3, 3) @ R_DOWN.T
        now = np.arctan2(M[1, 0], M[0, 0])
        return float(now + (yaw - now + np.pi / 2) % np.pi - np.pi / 2)

    def ik(self, tip, yaw: float, q0) -> np.ndarray:
        """Joints ``[6]`` that put the pinch point at ``tip`` ``[3]`` with the tool pointing down
        turned ``yaw``: damped least squares on the tool0 Jacobian (mj_jacSite), from joints ``q0``
        (50 iterations at most, to 1e-5 m and rad)."""
        tip = np.asarray(tip, float)
        if tip.shape != (3,):
            raise ValueError(f"tip must have shape [3], got {tip.shape}")
        mujoco, m, d = _mujoco(), self.model, self._scratch
        R = _yaw_matrix(yaw) @ R_DOWN
        goal = tip - R[:, 2] * PINCH  # tool0 lies PINCH back along the tool axis
        jac = np.zeros((6, m.nv))
        err = np.empty(6)
        q = np.array(q0, float)
        for _ in range(50):
            d.qpos[self._arm_q] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            E = R @ d.site_xmat[self._tool0].reshape(3, 3).T
            # sin(angle) * axis of the remaining rotation: the exact rotation vector's direction,
            # and zero only at the goal, at a fraction of its cost.
            err[:3] = goal - d.site_xpos[self._tool0]
            err[3:] = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
            if np.max(np.abs(err)) < 1e-5:
                break
            mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self._tool0)
            J = jac[:, self._arm_v]
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
            q = np.clip(q, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        return q

    def plan(self, tips, yaw: float, grips, q=None) -> np.ndarray:
        """Chunk rows ``[>= n, 7]`` that move the pinch point through ``tips`` ``[n, 3]`` (IK
        warm-started along the path from joints ``q``, default the last commanded target) turning the
        tool toward ``yaw``, with gripper commands ``grips`` ``[n]``. Where a joint would move faster
        than 80% of MAX_JOINT_SPEED (near the base axis a slow tip can need a fast shoulder), the
        step is split into rows that do not, so the expert is never clamped."""
        tips, grips = np.asarray(tips, float), np.asarray(grips, float)
        if tips.ndim != 2 or tips.shape[1] != 3 or grips.shape != tips.shape[:1]:
            raise ValueError(f"tips [n, 3] and grips [n] must agree, got {tips.shape} and {grips.shape}")
        rows, q = [], self._target[:6] if q is None else q
        M = forward_kinematics(q)[:3, :3] @ R_DOWN.T
        now, turn = np.arctan2(M[1, 0], M[0, 0]), YAW_RATE * self.dt
        for tip, grip in zip(tips, grips):
            now += np.clip(yaw - now, -turn, turn)  # turn the wrist smoothly, not in one row
            new = self.ik(tip, now, q)
            parts = max(1, int(np.ceil(np.abs(new - q).max() / (0.8 * MAX_JOINT_SPEED * self.dt))))
            rows += [np.append(q + (new - q) * (j / parts), grip) for j in range(1, parts + 1)]
            q = new
        return np.array(rows)

    def simulate_on_copy(self, q, gripper: float, rows, body: str) -> np.ndarray:
        """Planning on a copy: the current scene with the arm placed at rest at joints ``q`` and the
        gripper at closure ``gripper``, then chunk ``rows`` ``[K, 7]`` run as ``step`` would run them
        (clamped the same way). Returns the planar pose (x, y, yaw) of ``body`` after each row,
        ``[K, 3]``. The episode is untouched."""
        q = _as_joints(q, "q")
        if q.shape != (6,):
            raise ValueError(f"q must have shape [6], got {q.shape}")
        if not 0.0 <= gripper <= 1.0:
            raise ValueError(f"gripper must be in [0, 1], got {gripper!r}")
        rows, _ = self._safe(check_chunk(rows), q)
        mujoco, m, d, b = _mujoco(), self.model, self._copy, self._body(body)
        mujoco.mj_copyData(d, m, self.data)
        d.qpos[self._arm_q], d.qvel[self._arm_v] = q, 0.0
        d.qpos[self._finger_q] = gripper * FINGER_TRAVEL
        target, poses = np.append(q, gripper), np.empty((len(rows), 3))
        for k, row in enumerate(rows):
            target = self._physics(d, target, row[None])
            mujoco.mj_kinematics(m, d)  # the pose at the row's end, not a substep before it
            R = d.xmat[b].reshape(3, 3)
            poses[k] = d.xpos[b, 0], d.xpos[b, 1], np.arctan2(R[1, 0], R[0, 0])
        return poses


@dataclass(frozen=True, eq=False)
class _Snapshot:
    """What ``UR5Sim.get_state`` saves; callers treat it as opaque."""

    task: str
    physics: np.ndarray  # mj_getState(mjSTATE_INTEGRATION)
    body_pos: np.ndarray  # the model's body placements: the duck task's reset moves the basket there
    target: np.ndarray  # the setpoints the last step ended on
    clamp_count: int
    last_command: np.ndarray
    seed: int
    instruction: str
    task_values: dict  # the task's per-reset attributes (replaced at reset, never changed in place)


# --------------------------------------------------------------------------------------------
# The scene as MJCF: robot, table, lights, cameras, actuators.
# --------------------------------------------------------------------------------------------


def _f(x) -> str:
    """A float for MJCF with every digit a double holds (the kinematics must match DH to 1e-9)."""
    return f"{float(x):.17g}"


def _rx(alpha: float) -> str:
    return f"{_f(np.cos(alpha / 2))} {_f(np.sin(alpha / 2))} 0 0"


def _lookat(pos, target) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up in the image."""
    fwd = np.subtract(target, pos, dtype=float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _robot_xml() -> str:
    """The UR5 as nested bodies, one per DH frame: body i sits at frame i-1 and turns about its z, so
    the kinematics are the DH table exactly. Link shapes are primitives placed like the real links
    (the upper arm 13.6 cm out along the shoulder axis, the forearm back at 1.6 cm); the shapes carry
    the UR5's published link masses. Only the forearm, wrist and gripper collide (with objects and
    the table, never with each other): the base and upper arm stay far above the workspace."""
    d, a, al, T = DH_D, DH_A, DH_ALPHA, TORQUE_LIMITS
    return f"""
    <body name="base" childclass="ur5">
      <geom class="inert" type="cylinder" size="0.075 0.02" pos="0 0 0.02" rgba="0.2 0.3 0.5 1"/>
      <body name="shoulder_link" gravcomp="1">
        <inertial pos="0 0 0.06" mass="3.7" diaginertia="0.0103 0.0103 0.0067"/>
        <joint name="shoulder_pan" range="{_f(JOINT_LIMITS[0, 0])} {_f(JOINT_LIMITS[0, 1])}"
               actuatorfrcrange="{-T[0]:g} {T[0]:g}"/>
        <geom class="inert" type="cylinder" size="0.06 0.045" pos="0 0 0.05"/>
        <body name="upper_arm_link" gravcomp="1" pos="{_f(a[0])} 0 {_f(d[0])}" quat="{_rx(al[0])}">
          <inertial pos="-0.2125 0 0.136" mass="8.393" diaginertia="0.0151 0.1338 0.1338"/>
          <joint name="shoulder_lift" range="{_f(JOINT_LIMITS[1, 0])} {_f(JOINT_LIMITS[1, 1])}"
                 actuatorfrcrange="{-T[1]:g} {T[1]:g}"/>
          <geom class="inert" type="cylinder" size="0.06 0.07" pos="0 0 0.07" rgba="0.2 0.3 0.5 1"/>
          <geom class="inert" type="capsule" size="0.05" fromto="-0.05 0 0.136 -0.375 0 0.136"/>
          <body name="forearm_link" gravcomp="1" pos="{_f(a[1])} 0 {_f(d[1])}" quat="{_rx(al[1])}">
            <inertial pos="-0.196 0 0.016" mass="2.275" diaginertia="0.0040 0.0312 0.0312"/>
            <joint name="elbow" range="{_f(JOINT_LIMITS[2, 0])} {_f(JOINT_LIMITS[2, 1])}"
                   actuatorfrcrange="{-T[2]:g} {T[2]:g}"/>
            <geom class="inert" type="cylinder" size="0.05 0.06" pos="0 0 0.076" rgba="0.2 0.3 0.5 1"/>
            <geom type="capsule" size="0.04" fromto="-0.05 0 0.016 -0.35 0 0.016"/>
            <body name="wrist_1_link" gravcomp="1" pos="{_f(a[2])} 0 {_f(d[2])}" quat="{_rx(al[2])}">
              <inertial pos="0 0 0.1" mass="1.219" diaginertia="0.0022 0.0022 0.0022"/>
              <joint name="wrist_1" range="{_f(JOINT_LIMITS[3, 0])} {_f(JOINT_LIMITS[3, 1])}"
                     actuatorfrcrange="{-T[3]:g} {T[3]:g}"/>
              <geom type="cylinder" size="0.04" fromto="0 0 0.0 0 0 0.14" rgba="0.2 0.3 0.5 1"/>
              <body name="wrist_2_link" gravcomp="1" pos="{_f(a[3])} 0 {_f(d[3])}" quat="{_rx(al[3])}">
                <inertial pos="0 0 0.08" mass="1.219" diaginertia="0.0022 0.0022 0.0022"/>
                <joint name="wrist_2" range="{_f(JOINT_LIMITS[4, 0])} {_f(JOINT_LIMITS[4, 1])}"
                       actuatorfrcrange="{-T[4]:g} {T[4]:g}"/>
                <geom type="cylinder" size="0.04" fromto="0 0 0.04 0 0 0.12"/>
                <body name="wrist_3_link" gravcomp="1" pos="{_f(a[4])} 0 {_f(d[4])}" quat="{_rx(al[4])}">
                  <inertial pos="0 0 0.07" mass="0.19" diaginertia="0.0001 0.0001 0.0001"/>
                  <joint name="wrist_3" range="{_f(JOINT_LIMITS[5, 0])} {_f(JOINT_LIMITS[5, 1])}"
                         actuatorfrcrange="{-T[5]:g} {T[5]:g}"/>
                  <geom type="cylinder" size="0.038 0.02" pos="0 0 0.06" rgba="0.2 0.3 0.5 1"/>
                  <site name="tool0" pos="{_f(a[5])} 0 {_f(d[5])}" size="0.005" group="4"/>
                  <body name="hand" gravcomp="1" pos="0 0 {_f(d[5])}">
                    <inertial pos="0 0 0.03" mass="0.45" diaginertia="0.0006 0.0004 0.0004"/>
                    <geom class="hand" type="box" size="0.025 0.065 0.02" pos="0 0 0.02"/>
                    <site name="pinch" pos="0 0 {PINCH}" size="0.005" group="4"/>
                    <camera name="wrist" pos="0.04 0 0.045" xyaxes="0 1 0 1 0 0" fovy="80"/>
                    <body name="finger_left" gravcomp="1" pos="0 {FINGER_TRAVEL} 0">
                      <joint name="finger_left" class="finger" axis="0 -1 0"/>
                      <geom class="pad" pos="0 0.008 0.08"/>
                    </body>
                    <body name="finger_right" gravcomp="1" pos="0 -{FINGER_TRAVEL} 0">
                      <joint name="finger_right" class="finger" axis="0 1 0"/>
                      <geom class="pad" pos="0 -0.008 0.08"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _scene_xml(task_xml: str, image_size: int) -> str:
    """Robot, table, lights and cameras around the task's objects. Objects collide with everything
    (contype 1, conaffinity 3); robot geoms (contype 2, conaffinity 0) touch objects but not each
    other, so the arm never pays for self-contact."""
    # A PD servo per joint: kp on the position setpoint plus kv toward a velocity fed forward from
    # the setpoint's ramp (as servoj does), so the joints follow the ramp with little lag. Both
    # actuators and gravity compensation share the joint's torque rating (actuatorfrcrange).
    gains = list(zip(JOINT_NAMES, (4000, 4000, 3000, 600, 600, 400), (300, 300, 200, 30, 30, 20), TORQUE_LIMITS))
    arm = ([f'<position name="{n}" joint="{n}" kp="{kp}" forcerange="{-t} {t}"/>' for n, kp, _, t in gains]
           + [f'<velocity name="{n}_v" joint="{n}" kv="{kv}" forcerange="{-t} {t}"/>' for n, _, kv, t in gains])
    fingers = [f'<position name="{n}" joint="{n}" kp="1500" kv="20" forcerange="-5 5" '
               f'ctrlrange="0 {FINGER_TRAVEL}"/>' for n in ("finger_left", "finger_right")]
    return f"""<mujoco model="ur5">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <!-- No shadow map, no multisampling, coarser round shapes: ~5x cheaper frames on a CPU. -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <default>
    <default class="ur5">
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="1" actuatorgravcomp="true"/>
      <geom contype="2" conaffinity="0" rgba="0.78 0.78 0.8 1" density="0"/>
      <default class="inert"><geom contype="0"/></default>
      <default class="hand"><geom rgba="0.15 0.15 0.15 1"/></default>
      <default class="finger">
        <joint type="slide" range="0 {FINGER_TRAVEL}" armature="0.01" damping="5"
               actuatorgravcomp="false"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.012 0.008 0.04" rgba="0.15 0.15 0.15 1" density="600"
              friction="1.5 0.02 0.002" condim="4" solref="0.01 1"/>
      </default>
    </default>
    <default class="object"><geom contype="1" conaffinity="3"/></default>
    <default class="mark"><geom contype="0" conaffinity="0"/></default>
  </default>
  <worldbody>
    <light pos="-0.4 0 2.0" dir="0 0 -1" diffuse="0.5 0.5 0.5" specular="0 0 0" directional="true"/>
    <geom name="table" class="object" type="plane" size="0.55 0.5 0.5" pos="-0.45 0 0"
          rgba="0.55 0.53 0.5 1"/>
    <camera name="front" pos="-1.05 0 0.85" xyaxes="{_lookat((-1.05, 0, 0.85), (-0.48, 0, 0.0))}" fovy="41"/>
    <camera name="side" pos="-0.45 -0.95 0.6" xyaxes="{_lookat((-0.45, -0.95, 0.6), (-0.45, 0, 0.05))}" fovy="50"/>
{_robot_xml()}
{task_xml}
  </worldbody>
  <actuator>
    {chr(10).join(arm + fingers)}
  </actuator>
</mujoco>"""


# --------------------------------------------------------------------------------------------
# The four tasks: scene, randomised reset, success from sim state, and a scripted expert.
# --------------------------------------------------------------------------------------------


def _join(*segments) -> tuple[np.ndarray, np.ndarray]:
    """Expert plan pieces ``(points [n, 3], gripper command)`` joined into (tips, grips)."""
    return (np.concatenate([p for p, _ in segments]),
            np.concatenate([np.full(len(p), g, float) for p, g in segments]))


def _hold(point, n: int) -> np.ndarray:
    return np.repeat(np.asarray(point, float)[None], n, 0)


def _line(start, goal, step: float) -> np.ndarray:
    """Points from ``start`` (excluded) to ``goal`` (included) at most ``step`` apart: ``[n, 3]``."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    n = max(1, int(np.ceil(np.linalg.norm(goal - start) / step - 1e-9)))
    return start + (goal - start) * (np.arange(1, n + 1) / n)[:, None]


class _Task:
    """One task. ``reset`` places the objects from ``rng`` and returns the instruction; ``expert``
    plans from the current state: pinch points ``[n, 3]``, gripper commands ``[n]`` and a tool yaw.
    Tasks use only UR5Sim's public scene API. Values a reset chooses are attributes that each reset
    replaces and nothing changes in place: ``UR5Sim.get_state`` copies them shallowly."""

    max_chunks: int

    def xml(self) -> str:
        raise NotImplementedError

    def reset(self, sim: UR5Sim, rng: np.random.Generator) -> str:
        raise NotImplementedError

    def success(self, sim: UR5Sim) -> bool:
        raise NotImplementedError

    def success_parts(self, sim: UR5Sim) -> dict:
        raise NotImplementedError

    def expert(self, sim: UR5Sim) -> tuple[np.ndarray, np.ndarray, float]:
        raise NotImplementedError


class _Laptop(_Task):
    """A laptop with its hinge toward the robot, base within +-10 cm (x), +-15 cm (y) and +-60 deg of
    yaw of its nominal pose; the lid starts open 95..115 deg and leans toward
    the robot. The hinge has friction (a real laptop's lid stays where it is put), so do-nothing
    fails; the expert pushes the lid's top edge over along its arc until it is shut."""

    max_chunks = 10
    DEPTH, WIDTH, BASE_H, LID_T = 0.22, 0.30, 0.02, 0.008
    RADIUS = 0.20  # where along the lid the expert pushes (m from the hinge)
    SHUT = np.radians(3.0)
    SLIP = 0.02  # m the base may slide from its reset and the episode still count
    SWEEP = 1.0  # rad/s of lid angle while pushing
    Z_SAFE = 0.32  # m: above the highest point the lid reaches, for moving over it

    def xml(self) -> str:
        D, W, H, T = self.DEPTH, self.WIDTH, self.BASE_H, self.LID_T
        return f"""
    <body name="laptop" pos="-0.4 0 {H}">
      <freejoint name="laptop"/>
      <geom class="object" type="box" size="{D / 2} {W / 2} {H / 2}" pos="{D / 2} 0 {-H / 2}" mass="1.5"
            rgba="0.12 0.12 0.14 1"/>
      <body name="lid">
        <joint name="lid" type="hinge" axis="0 -1 0" range="0 2.1" damping="0.2" frictionloss="0.4"/>
        <geom type="box" size="{D / 2} {W / 2} {T / 2}" pos="{D / 2} 0 {T / 2}" mass="0.4"
              contype="0" conaffinity="2" rgba="0.1 0.55 0.95 1"/>
      </body>
    </body>"""

    def reset(self, sim, rng):
        # The body frame sits on the hinge line, on top of the base; its x axis points from the
        # hinge across the keyboard, away from the robot (yaw pi).
        pos = np.array([-0.40 + rng.uniform(-0.10, 0.10), rng.uniform(-0.15, 0.15), self.BASE_H])
        sim.set_free_body("laptop", pos, np.pi + rng.uniform(-1, 1) * np.radians(60))
        sim.set_joint_qpos("lid", np.radians(rng.uniform(95, 115)))
        self.start = pos[:2]
        return "close the laptop"

    def lid_angle(self, sim) -> float:
        return sim.joint_qpos("lid")

    def moved(self, sim) -> float:
        """How far (m) the base has slid from where the reset put it."""
        return float(np.linalg.norm(sim.body_pos("laptop")[:2] - self.start))

    def success(self, sim):
        return self.lid_angle(sim) < self.SHUT and self.moved(sim) <= self.SLIP

    def success_parts(self, sim):
        lid, moved = self.lid_angle(sim), self.moved(sim)
        return {"lid_shut": bool(lid < self.SHUT), "base_in_place": bool(moved <= self.SLIP),
                "lid_deg": float(np.degrees(lid)), "base_moved_cm": 100 * moved}

    def _arc(self, phi, gap):
        """Pinch points ``[n, 3]`` in the laptop frame touching the lid's outer face at RADIUS when
        the lid stands at ``phi``, ``gap`` off it: the finger's extent toward the face (its 1.2 cm
        half thickness sideways, 2 cm of pad below the pinch point) keeps the pads off the lid."""
        phi = np.atleast_1d(phi)
        u = np.stack([np.cos(phi), np.zeros_like(phi), np.sin(phi)], -1)
        n = np.stack([-np.sin(phi), np.zeros_like(phi), np.cos(phi)], -1)
        reach = self.LID_T + 0.012 * np.abs(np.sin(phi)) + 0.02 * np.maximum(np.cos(phi), 0) + gap
        return self.RADIUS * u + reach[:, None] * n

    def expert(self, sim):
        theta = self.lid_angle(sim)
        origin, yaw = sim.body_pos("laptop"), sim.body_yaw("laptop")
        R = _yaw_matrix(yaw)
        tip, step = sim.tip(), SPEED * sim.dt
        grip_yaw = sim.grip_yaw(yaw + np.pi / 2)  # pads side by side along the hinge: a wide pusher
        if theta < self.SHUT:  # shut: lift clear of the lid
            return (*_join((_line(tip, tip + [0, 0, max(0.0, 0.25 - tip[2])], step), 1.0)), grip_yaw)
        local = R.T @ (tip - origin)
        phis = np.linspace(theta - 0.1, theta + 0.45, 56)
        dist = np.linalg.norm(self._arc(phis, 0.0) - local, axis=1)
        if dist.min() < 0.045 and abs(local[1]) < self.WIDTH / 2 - 0.03:
            # In contact or about to be: sweep the lid down along its arc, a little past shut.
            start = min(phis[np.argmin(dist)], theta)
            phi = np.maximum(start - self.SWEEP * sim.dt * np.arange(1, 100), -0.012)
            phi = phi[: int(np.argmax(phi <= -0.012)) + 3]  # end with two rows pressing it shut
            return (*_join((origin + self._arc(phi, 0.0) @ R.T, 1.0)), grip_yaw)
        # Approach: a point on the robot's side of the lid, moving over the lid at a safe height
        # unless already above the approach point.
        pre = origin + R @ self._arc(theta + 0.3, 0.02)[0]
        if np.linalg.norm((pre - tip)[:2]) < 0.02:
            path = _line(tip, pre, step)
        else:
            up = np.array([tip[0], tip[1], max(tip[2], self.Z_SAFE)])
            over = np.array([pre[0], pre[1], up[2]])
            path = np.concatenate([_line(tip, up, step), _line(up, over, step), _line(over, pre, step)])
        return (*_join((path, 1.0)), grip_yaw)


def _pick_place(sim: UR5Sim, body: str, grasp, place, hover_z: float) -> list:
    """The rest of a pick-and-place from the current state, as plan segments: rise (low paths would
    sweep other objects), over ``grasp`` (the pinch point that holds ``body``), open, down, close,
    up, over ``place`` (where the pinch point lets go), down, open. Steps already done are skipped:
    the expert re-plans from whatever state each chunk reaches."""
    tip, grip, step = sim.tip(), sim.gripper_state(), SPEED * sim.dt
    grasp, place = np.asarray(grasp, float), np.asarray(place, float)
    held = sim.touching(body) and grip > 0.2 and np.linalg.norm((grasp - tip)[:2]) < 0.02
    hover = lambda p: np.array([p[0], p[1], hover_z])  # noqa: E731
    goal = place if held else grasp
    segments, at = [], tip
    if tip[2] < hover_z - 0.01 and np.linalg.norm((goal - tip)[:2]) > 0.01:
        at = hover(tip)
        segments.append((_line(tip, at, step), float(held)))
    if not held:
        if np.linalg.norm(grasp - tip) > 0.01:  # not already closing around it
            if np.linalg.norm((grasp - at)[:2]) > 0.01:
                segments.append((_line(at, hover(grasp), step), 0.0))
                at = hover(grasp)
            if grip > 0.1:  # open before going down around it
                segments.append((_hold(at, 3), 0.0))
            segments.append((_line(at, grasp, step), 0.0))
        segments += [(_hold(grasp, 4), 1.0), (_line(grasp, hover(grasp), step), 1.0)]
        at = hover(grasp)
    if np.linalg.norm((place - at)[:2]) > 0.01:
        segments.append((_line(at, hover(place), step), 1.0))
        at = hover(place)
    return segments + [(_line(at, place, step), 1.0), (_hold(place, 3), 0.0)]


class _Duck(_Task):
    """Four ducks (red, yellow, green, blue: a 6 cm cylinder body that collides, a drawn head and
    beak) scattered on the table and a basket; the instruction names one duck (colour = seed % 4,
    so any four consecutive seeds cover every colour once). The expert hovers over the named duck,
    descends, grasps, lifts, carries it over the basket at a height that clears the other ducks, and
    lets go."""

    max_chunks = 10
    COLORS = {"red": "0.9 0.1 0.1", "yellow": "0.95 0.85 0.1", "green": "0.1 0.7 0.2", "blue": "0.1 0.3 0.95"}
    R, H = 0.03, 0.05  # duck body radius and height (m)
    INNER, WALL = 0.08, 0.06  # basket inner half width and wall height (m)
    BROWN = "0.35 0.2 0.08 1"
    HOVER = 0.12  # pinch height for moving over the table: a held duck clears the others and the rim

    def xml(self) -> str:
        ducks = "".join(f"""
    <body name="duck_{name}" pos="{-0.4 - 0.1 * i} 0.2 0">
      <freejoint/>
      <geom class="object" type="cylinder" size="{self.R} {self.H / 2}" pos="0 0 {self.H / 2}" mass="0.06"
            rgba="{rgba} 1"/>
      <geom class="mark" type="sphere" size="0.02" pos="0.015 0 {self.H + 0.012}" rgba="{rgba} 1"/>
      <geom class="mark" type="box" size="0.012 0.008 0.004" pos="0.04 0 {self.H + 0.012}" rgba="1 0.5 0 1"/>
    </body>""" for i, (name, rgba) in enumerate(self.COLORS.items()))
        c, w, t = self.INNER, self.WALL, 0.01
        walls = "".join(f'<geom class="object" type="box" size="{sx} {sy} {w / 2}" pos="{px} {py} {w / 2}" '
                        f'rgba="{self.BROWN}"/>'
                        for sx, sy, px, py in ((t / 2, c + t, c + t / 2, 0), (t / 2, c + t, -c - t / 2, 0),
                                               (c, t / 2, 0, c + t / 2), (c, t / 2, 0, -c - t / 2)))
        return f"""
    <body name="basket" pos="-0.5 0 0">
      <geom class="object" type="box" size="{c} {c} 0.004" pos="0 0 0.004" rgba="{self.BROWN}"/>
      {walls}
    </body>{ducks}"""

    def reset(self, sim, rng):
        basket = np.array([rng.uniform(-0.58, -0.42), rng.uniform(-0.18, 0.18)])
        sim.model.body_pos[sim.model.body("basket").id, :2] = basket
        # Room for the open fingers, which reach 6.6 cm to either side along world x (the expert's
        # yaw): a duck clears the basket and the other ducks along x by that, along y by its body.
        def clear(p, q, along_x, along_y):
            return abs(p[0] - q[0]) > along_x or abs(p[1] - q[1]) > along_y

        spots = []
        while len(spots) < len(self.COLORS):
            p = np.array([rng.uniform(-0.66, -0.30), rng.uniform(-0.26, 0.26)])
            if clear(p, basket, 0.17, 0.13) and all(clear(p, q, 0.11, 0.075) for q in spots):
                spots.append(p)
        for name, p in zip(self.COLORS, spots):
            sim.set_free_body(f"duck_{name}", [p[0], p[1], 0.0], rng.uniform(-np.pi, np.pi))
        self.color = tuple(self.COLORS)[sim.seed % len(self.COLORS)]
        return f"put the {self.color} duck in the basket"

    def _in_basket(self, sim, name) -> bool:
        rel = sim.body_pos(f"duck_{name}") - sim.model.body_pos[sim.model.body("basket").id]
        return bool(np.all(np.abs(rel[:2]) < self.INNER) and rel[2] < self.WALL)

    def success(self, sim):
        others = [c for c in self.COLORS if c != self.color]
        return (self._in_basket(sim, self.color) and not sim.touching(f"duck_{self.color}")
                and not any(self._in_basket(sim, c) for c in others))

    def success_parts(self, sim):
        return {"target_in_basket": int(self._in_basket(sim, self.color)),
                "target_touched": int(sim.touching(f"duck_{self.color}")),
                "others_in_basket": sum(int(self._in_basket(sim, c)) for c in self.COLORS if c != self.color)}

    def expert(self, sim):
        duck, tip, yaw = sim.body_pos(f"duck_{self.color}"), sim.tip(), sim.grip_yaw(0.0)
        basket = sim.model.body_pos[sim.model.body("basket").id]
        if self._in_basket(sim, self.color) and not sim.touching(f"duck_{self.color}"):  # delivered
            return (*_join((_line(tip, [tip[0], tip[1], self.HOVER], SPEED * sim.dt), 0.0)), yaw)
        # Grasp the body at its middle; let go right over the basket, from carrying height.
        place = [basket[0], basket[1], self.HOVER]
        return (*_join(*_pick_place(sim, f"duck_{self.color}", duck + [0, 0, self.H / 2], place, self.HOVER)), yaw)


def _clip_convex(poly: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """``poly`` ∩ ``clip`` for convex polygons ``[n, 2]`` in counter-clockwise order (Sutherland-Hodgman)."""
    for a, b in zip(clip, np.roll(clip, -1, 0)):
        if len(poly) == 0:
            break
        edge = b - a
        side = edge[0] * (poly[:, 1] - a[1]) - edge[1] * (poly[:, 0] - a[0])  # >= 0: inside
        out = []
        for i in range(len(poly)):
            j = (i + 1) % len(poly)
            if side[i] >= 0:
                out.append(poly[i])
            if (side[i] >= 0) != (side[j] >= 0):
                out.append(poly[i] + (poly[j] - poly[i]) * (side[i] / (side[i] - side[j])))
        poly = np.array(out).reshape(-1, 2)
    return poly


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


class _PushT(_Task):
    """gym-pusht on a table: a T block (a 16 x 4 cm bar and a 4 x 12 cm stem, gym-pusht's 4:1 and
    1:3) and the target T drawn on the table at a fixed pose, as in gym-pusht; success is coverage
    >= 0.95 (area of block ∩ target / target area, gym-pusht's score). The expert pushes with the
    closed fingers. Pushing is not invertible by hand, so it plans with the simulator: on a copy of
    the state (the arm placed at the push's start) it tries the TRIES straight pushes, square to the
    T's outline or 0.4 rad off, that most move their contact point toward its place in the target,
    and takes the push and length that leave the least pose error and missing coverage."""

    max_chunks = 20
    U = 0.04  # the T's unit (m)
    RECTS = np.array([[-2, 0, 2, 1], [-0.5, 1, 0.5, 4]]) * U  # (x0, y0, x1, y1) in the T's frame
    OUTLINE = np.array([[-2, 0], [2, 0], [2, 1], [0.5, 1], [0.5, 4], [-0.5, 4], [-0.5, 1], [-2, 1]]) * U
    CONCAVE = (3, 6)  # OUTLINE corners where the pusher cannot reach into
    GOAL = np.array([-0.47, 0.0, np.pi / 4])  # x, y, yaw
    HEIGHT, PUSH_Z, SAFE_Z = 0.03, 0.035, 0.08  # block height; pinch heights for pushing and moving over
    ANGLE_WEIGHT = 0.08  # m of position error worth one rad of yaw error (equal loss of coverage)
    PUSH_SPEED, MAX_PUSH = 0.1, 0.08  # m/s and m of one push
    TRIES = 16  # pushes simulated per plan

    def __init__(self):
        self._cache = (None, None)

    def xml(self) -> str:
        def boxes(cls, z, rgba, extra=""):
            return "".join(
                f'<geom class="{cls}" type="box" size="{(x1 - x0) / 2} {(y1 - y0) / 2} {z / 2}" '
                f'pos="{(x0 + x1) / 2} {(y0 + y1) / 2} {z / 2}" rgba="{rgba}" {extra}/>'
                for x0, y0, x1, y1 in self.RECTS)
        g = self.GOAL
        return f"""
    <body name="target" pos="{g[0]} {g[1]} 0" quat="{' '.join(map(str, _quat_yaw(g[2])))}">
      {boxes("mark", 0.001, "0.3 0.85 0.3 1")}
    </body>
    <body name="tee" pos="-0.5 0.1 0">
      <freejoint/>
      {boxes("object", self.HEIGHT, "0.85 0.35 0.1 1", 'mass="0.1" friction="0.4" priority="1"')}
    </body>"""

    def polygons(self, pose) -> list:
        """The T at ``pose`` (x, y, yaw) as its two rectangles ``[4, 2]``, counter-clockwise."""
        R = _yaw_matrix(pose[2])[:2, :2]
        return [np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) @ R.T + pose[:2] for x0, y0, x1, y1 in self.RECTS]

    def coverage(self, pose) -> float:
        goal = self.polygons(self.GOAL)
        inter = sum(_area(_clip_convex(a, b)) for a in self.polygons(pose) for b in goal)
        return inter / sum(_area(b) for b in goal)

    def pose(self, sim) -> np.ndarray:
        """The block's planar pose (x, y, yaw)."""
        return np.append(sim.body_pos("tee")[:2], sim.body_yaw("tee"))

    def error(self, pose) -> float:
        return float(np.linalg.norm(pose[:2] - self.GOAL[:2]) + self.ANGLE_WEIGHT * abs(_wrap(pose[2] - self.GOAL[2])))

    def reset(self, sim, rng):
        while True:
            pose = self.GOAL + [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-1, 1) * np.pi / 2]
            if self.coverage(pose) < 0.5:
                break
        sim.set_free_body("tee", [pose[0], pose[1], 0.0], pose[2])
        self._cache = (None, None)
        return "push the T to the target"

    def success(self, sim):
        return self.success_parts(sim)["coverage"] >= 0.95

    def success_parts(self, sim):
        return {"coverage": float(self.coverage(self.pose(sim)))}

    def _contacts(self):
        """Push points on the T's outline (its frame) with their outward normals: every <= 2 cm along
        each edge, kept off the concave corners (the pusher is 3.2 cm wide) and near convex ones."""
        points, normals = [], []
        n = len(self.OUTLINE)
        for i in range(n):
            a, b = self.OUTLINE[i], self.OUTLINE[(i + 1) % n]
            length = np.linalg.norm(b - a)
            lo = 0.022 if i in self.CONCAVE else 0.008
            hi = length - (0.022 if (i + 1) % n in self.CONCAVE else 0.008)
            for t in np.linspace(lo, hi, max(1, int(np.ceil((hi - lo) / 0.02)) + 1)):
                points.append(a + (b - a) * t / length)
                normals.append(np.array([b[1] - a[1], a[0] - b[0]]) / length)
        return np.array(points), np.array(normals)

    def cost(self, pose) -> float:
        """What the pushing expert minimises: the pose error, plus the coverage still missing (the
        score itself, which the pose error only approximates near the goal)."""
        return self.error(pose) + 0.05 * (1.0 - self.coverage(pose))

    def _best_push(self, sim, yaw):
        """Try pushes on a copy of the state; returns (start, direction, length, step) in the world."""
        pose = self.pose(sim)
        key = np.round(pose, 4).tobytes()  # the block has not moved: same plan
        if self._cache[0] == key:
            return self._cache[1]
        R = _yaw_matrix(pose[2])[:2, :2]
        points, normals = self._contacts()
        points, normals = points @ R.T + pose[:2], normals @ R.T
        # Push straight at the edge or 0.4 rad to either side of it.
        dirs = np.stack([-normals @ _yaw_matrix(a)[:2, :2].T for a in (0.0, 0.4, -0.4)], 1)
        # Simulate only the pushes that move their contact point most toward where the goal pose
        # puts it: a cheap first cut, the simulation decides among them.
        to_goal = (points - pose[:2]) @ R @ _yaw_matrix(self.GOAL[2])[:2, :2].T + self.GOAL[:2] - points
        score = np.einsum("ijk,ik->ij", dirs, to_goal)
        err = self.error(pose)
        # Shorter, finer pushes near the goal: coverage 0.95 needs the pose to a few mm.
        step = float(np.clip(0.5 * err, 0.002, self.PUSH_SPEED * sim.dt))
        length = float(np.clip(4 * err, 0.01, self.MAX_PUSH))
        tool_x = _yaw_matrix(yaw)[:2, :2] @ R_DOWN[:2, 0]
        best = (np.inf, None)
        tip_now = sim.tip()
        for flat in np.argsort(score, axis=None)[::-1][:self.TRIES]:
            i, j = np.unravel_index(flat, score.shape)
            nrm, u = normals[i], np.append(dirs[i, j], 0.0)
            # Start 3 mm off the edge, beyond the pads' half extent toward it.
            reach = 0.012 * abs(nrm @ tool_x) + 0.016 * np.sqrt(max(0.0, 1 - (nrm @ tool_x) ** 2)) + 0.003
            start = np.array([*(points[i] + nrm * reach), self.PUSH_Z])
            n = int(np.ceil((0.003 + length) / step))
            tips = start + u * step * np.arange(1, n + 1)[:, None]
            q0 = sim.ik(start, yaw, sim.last_command[-1, :6])
            rows = sim.plan(tips, yaw, np.ones(n), q0)
            travel = 0.002 * np.linalg.norm(start - tip_now)  # between equals, the nearer push
            for row, after in zip(rows, sim.simulate_on_copy(q0, 1.0, rows, "tee")):
                cost = self.cost(after) + travel
                if cost < best[0]:
                    T = forward_kinematics(row[:6])
                    best = (cost, (start, u, (T[:3, 3] + T[:3, 2] * PINCH - start) @ u, step))
        self._cache = (key, best[1])
        return best[1]

    def expert(self, sim):
        tip = sim.tip()
        yaw = sim.grip_yaw(0.0)
        if self.success(sim):  # done: lift off the block
            return (*_join((_line(tip, [tip[0], tip[1], self.SAFE_Z + 0.05], SPEED * sim.dt), 1.0)), yaw)
        start, direction, length, step = self._best_push(sim, yaw)
        end = start + direction * length
        along = (tip - start) @ direction
        on_line = np.linalg.norm(tip - start - along * direction) < 0.006
        if abs(tip[2] - self.PUSH_Z) < 0.01 and 0 <= along < length and on_line:
            return (*_join((_line(tip, end, step), 1.0)), yaw)  # already on this push's line
        move = SPEED * sim.dt
        if np.linalg.norm((start - tip)[:2]) < 0.015 and abs(tip[2] - self.PUSH_Z) < 0.01:
            approach = _line(tip, start, move)
        else:  # up, over the block, down beside it
            up = np.array([tip[0], tip[1], max(tip[2], self.SAFE_Z)])
            over = np.array([start[0], start[1], up[2]])
            approach = np.concatenate([_line(tip, up, move), _line(up, over, move), _line(over, start, move)])
        return (*_join((approach, 1.0), (_line(start, end, step), 1.0)), yaw)


class _Cup(_Task):
    """Four nesting cups (outer radius 4.2 .. 2.1 cm, tapered, walls of 12 boxes) upright at random
    places. The expert builds the column on the biggest cup: it puts cup 1 into cup 0, then cup 2
    into cup 1, then cup 3 into cup 2, each a grasp at the rim from outside and a release with the
    cup's bottom just inside the rim below (the taper centres the falling cup)."""

    max_chunks = 36
    RADII = (0.042, 0.035, 0.028, 0.021)  # outer radius at the rim (m); the taper takes 6 mm off
    HEIGHTS = (0.05, 0.046, 0.042, 0.038)
    COLORS = ("0.9 0.45 0.1", "0.55 0.2 0.75", "0.1 0.65 0.7", "0.95 0.85 0.2")
    WALL, TAPER, FACETS, BOTTOM = 0.004, 0.006, 12, 0.006  # m, m, walls, m
    HOVER = 0.13  # pinch height for carrying: a held cup clears the column and the other cups

    def xml(self) -> str:
        bodies = []
        for i, (r, h, rgba) in enumerate(zip(self.RADII, self.HEIGHTS, self.COLORS)):
            t, rb = self.WALL, r - self.TAPER
            tilt = np.arctan2(self.TAPER, h)
            half = 0.5 * h / np.cos(tilt)
            width = 2 * (r - t / 2) * np.tan(np.pi / self.FACETS) * 1.05  # overlap: no gaps at corners
            walls = []
            for k in range(self.FACETS):
                a = 2 * np.pi * k / self.FACETS
                quat = _quat_mul(_quat_yaw(a), [np.cos(tilt / 2), 0.0, np.sin(tilt / 2), 0.0])
                rho = (rb + r) / 2 - t / 2
                # Walls start 2 mm up: the cup stands on its bottom alone (few contacts).
                walls.append(f'<geom class="object" type="box" size="{t / 2} {width / 2} {half}" '
                             f'pos="{rho * np.cos(a):.6f} {rho * np.sin(a):.6f} {h / 2 + 0.002}" '
                             f'quat="{" ".join(f"{v:.6f}" for v in quat)}" rgba="{rgba} 1"/>')
            # A square bottom: box-box and box-plane contacts are exact and stable; a disc covers it.
            # 6 mm thick: a cup dropped into the one below (~0.9 m/s) must not pass through it.
            side, b = (rb - t) / np.sqrt(2), self.BOTTOM
            bodies.append(f"""
    <body name="cup_{i}" pos="{-0.4 - 0.1 * i} -0.2 0">
      <freejoint/>
      <geom class="object" type="box" size="{side} {side} {b / 2}" pos="0 0 {b / 2}" mass="0.01" rgba="{rgba} 1"/>
      <geom class="mark" type="cylinder" size="{rb - t} {b / 2}" pos="0 0 {b / 2 + 1e-4}" rgba="{rgba} 1"/>
      {"".join(walls)}
    </body>""")
        return "".join(bodies)

    def reset(self, sim, rng):
        spots = []
        while len(spots) < len(self.RADII):
            p = np.array([rng.uniform(-0.64, -0.34), rng.uniform(-0.24, 0.24)])
            if all(np.linalg.norm(p - q) > 0.13 for q in spots):
                spots.append(p)
        for i, p in enumerate(spots):
            sim.set_free_body(f"cup_{i}", [p[0], p[1], 0.0], rng.uniform(-np.pi, np.pi))
        return "nest the cups"

    def _nested(self, sim, i) -> bool:
        """Cup ``i`` stands upright inside cup ``i - 1``, on its bottom."""
        inner, outer = sim.body_pos(f"cup_{i}"), sim.body_pos(f"cup_{i - 1}")
        upright = sim.data.xmat[sim.model.body(f"cup_{i}").id][8] > np.cos(np.radians(10))
        return bool(upright and np.linalg.norm((inner - outer)[:2]) < 0.01 and 0 < inner[2] - outer[2] < 0.02)

    def success(self, sim):
        return (all(self._nested(sim, i) for i in range(1, len(self.RADII)))
                and not any(sim.touching(f"cup_{i}") for i in range(len(self.RADII))))

    def success_parts(self, sim):
        return {"nested": sum(int(self._nested(sim, i)) for i in range(1, len(self.RADII))),
                "touched": sum(int(sim.touching(f"cup_{i}")) for i in range(len(self.RADII)))}

    def expert(self, sim):
        tip, yaw = sim.tip(), sim.grip_yaw(0.0)
        todo = [i for i in range(1, len(self.RADII)) if not self._nested(sim, i)]
        if not todo:  # the column stands: open and rise
            return (*_join((_line(tip, [tip[0], tip[1], self.HOVER], SPEED * sim.dt), 0.0)), yaw)
        i = todo[0]
        cup, below = sim.body_pos(f"cup_{i}"), sim.body_pos(f"cup_{i - 1}")
        # Grasp 1.2 cm under the rim; let go with the pads 5 mm over the rim of the cup below.
        grasp = cup + [0, 0, self.HEIGHTS[i] - 0.012]
        place = below + [0, 0, self.HEIGHTS[i - 1] + 0.025]
        return (*_join(*_pick_place(sim, f"cup_{i}", grasp, place, self.HOVER)), yaw)


_TASK_TYPES = {"laptop": _Laptop, "duck": _Duck, "pusht": _PushT, "cup": _Cup}


# --------------------------------------------------------------------------------------------
# Episodes: recording a policy, saving and loading demonstrations.
# --------------------------------------------------------------------------------------------

_EPISODE_ARRAYS = ("images", "joints", "gripper", "tcp", "successes", "actions")
_EPISODE_SCALARS = {"success": bool, "seed": int, "task": str, "instruction": str}


def expert_policy(env: UR5Sim):
    """The scripted expert as a ``policy(obs) -> chunk`` (it reads the sim's privileged state)."""
    return lambda obs: env.expert_chunk()


def hold_policy(obs: Observation) -> np.ndarray:
    """Do nothing: a chunk that holds the joints and gripper where they are."""
    return np.append(obs.joints, obs.gripper)[None].repeat(CHUNK, 0)


def play_policy(env: UR5Sim, rng: np.random.Generator, i: int):
    """The policy of play episode ``i``, the non-expert actions a world model must see to judge a
    policy's actions: every fourth a smooth random joint walk from wherever the arm is with a random
    gripper, the others the expert's chunk plus a smooth random joint offset (scale 0.05, 0.15 or
    0.3 rad) and sometimes a flipped gripper."""
    if i % 4 == 3:
        def walk(obs):
            steps = np.cumsum(rng.normal(0, 0.05, (CHUNK, 6)), 0)
            return np.column_stack([obs.joints + steps, np.full(CHUNK, float(rng.random() < 0.3))])

        return walk
    scale = rng.choice([0.05, 0.15, 0.3])

    def perturbed(obs):
        chunk = env.expert_chunk()
        chunk[:, :6] += rng.normal(0, scale, 6) * np.linspace(0.3, 1.0, len(chunk))[:, None]
        if rng.random() < 0.1:
            chunk[:, 6] = 1.0 - chunk[:, 6]
        return chunk

    return perturbed


def collect(task: str, count: int, first_seed: int, kind, image_size: int = 64, cameras=("front", "wrist"),
            log=print) -> list:
    """``count`` episodes from seeds ``first_seed``.. of the expert (``kind`` "expert", each stopped at
    its first success), of ``play_policy`` ("play") or of any policy ``kind(env, rng, i)`` makes for
    episode i (those two: the task's whole time limit), with progress."""
    if not (kind in ("expert", "play") or callable(kind)):
        raise ValueError(f"kind must be 'expert', 'play' or a policy factory (env, rng, i) -> policy, got {kind!r}")
    env = UR5Sim(task, image_size=image_size, cameras=cameras)
    rng = np.random.default_rng(first_seed)
    make = {"expert": lambda env, rng, i: expert_policy(env), "play": play_policy}.get(kind, kind)
    episodes, start, label = [], time.time(), kind if isinstance(kind, str) else "policy"
    for i in range(count):
        episodes.append(record_episode(env, make(env, rng, i), seed=first_seed + i, stop_on_success=kind == "expert"))
        if (i + 1) % max(1, count // 5) == 0 or i + 1 == count:
            el = time.time() - start
            log(f"  {label} episodes {i + 1}/{count}  {el:6.1f}s elapsed, ETA {el / (i + 1) * (count - i - 1):6.1f}s")
    return episodes


def record_episode(env: UR5Sim, policy, seed: int, max_chunks: int | None = None,
                   stop_on_success: bool = True) -> dict:
    """Run ``policy(obs) -> chunk [K, 7]`` from ``env.reset(seed)`` and record one observation per
    control step: ``images`` uint8 [T+1, V, H, W, 3], ``joints`` [T+1, 6], ``gripper`` [T+1],
    ``tcp`` [T+1, 6] (before each step and after the last), ``successes`` [T+1] (``success()`` at
    each of those moments), ``actions`` [T, 7] (the rows actually commanded, after clamping),
    ``success`` (at the end), ``seed``, ``task``, ``instruction``. Stops after the
    first chunk that ends in success (if ``stop_on_success``) or after ``max_chunks`` chunks
    (default ``env.max_chunks``)."""
    max_chunks = env.max_chunks if max_chunks is None else max_chunks
    if not isinstance(max_chunks, (int, np.integer)) or max_chunks < 1:
        raise ValueError(f"max_chunks must be a positive int or None, got {max_chunks!r}")
    obs = env.reset(seed)
    frames, actions, successes = [obs], [], [env.success()]
    for _ in range(max_chunks):
        for row in check_chunk(policy(obs)):  # row by row, so every control step is observed
            obs = env.step(row[None])
            frames.append(obs)
            actions.append(env.last_command[0])
            successes.append(env.success())
        if stop_on_success and successes[-1]:
            break
    return {"images": np.stack([o.images for o in frames]), "joints": np.stack([o.joints for o in frames]),
            "gripper": np.array([o.gripper for o in frames]), "tcp": np.stack([o.tcp for o in frames]),
            "successes": np.array(successes), "actions": np.array(actions).reshape(-1, 7),
            "success": successes[-1], "seed": env.seed,
            "task": env.task, "instruction": env.instruction}


def save_episodes(path, episodes) -> None:
    """All ``episodes`` (dicts from record_episode) in one compressed npz file at ``path``. Written to
    a temporary file beside it and renamed: an interrupted save leaves ``path`` as it was."""
    flat = {"count": np.array(len(episodes))}
    for i, ep in enumerate(episodes):
        missing = (set(_EPISODE_ARRAYS) | set(_EPISODE_SCALARS)) - set(ep)
        if missing:
            raise ValueError(f"episodes[{i}] lacks {sorted(missing)}")
        for key in (*_EPISODE_ARRAYS, *_EPISODE_SCALARS):
            flat[f"{i}/{key}"] = np.asarray(ep[key])
    atomic_write(path, lambda f: np.savez_compressed(f, **flat))  # a file object: numpy adds ".npz" to a bare path


def atomic_write(path, write) -> None:
    """``write(f)`` into a new binary file beside ``path``, then rename it over ``path``: an
    interrupted write (Ctrl-C, a kill) leaves ``path`` as it was, never half a file."""
    path = os.fspath(path)
    tmp = f"{path}.{os.getpid()}-{os.urandom(4).hex()}.tmp"
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # the data is on disk before the name points at it
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):  # interrupted before the rename
            os.remove(tmp)


def load_episodes(path) -> list[dict]:
    """The episodes saved by save_episodes, as the same dicts. A missing file raises
    FileNotFoundError; a file that is not such an npz (e.g. truncated) raises ValueError naming it."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path {str(path)!r}: no such episode file")
    try:
        with np.load(path, allow_pickle=False) as f:
            files = {k: f[k] for k in f.files}
        episodes = []
        for i in range(int(files["count"])):
            ep = {k: files[f"{i}/{k}"] for k in _EPISODE_ARRAYS}
            ep.update({k: cast(files[f"{i}/{k}"][()]) for k, cast in _EPISODE_SCALARS.items()})
            episodes.append(ep)
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"path {str(path)!r} is not a complete episode file written by save_episodes ({err}); "
                         "delete it to record it again") from err
    return episodes


# --------------------------------------------------------------------------------------------
# The real-time client interface (UR "Client Interfaces", port 30003): a big-endian int32 total
# length, then big-endian doubles. Controllers append fields from version to version (1044 bytes on
# 1.8, 1060 on 3.0-3.1, 1108 on 3.2-3.4, 1116 on 3.5+ and 5.x), so fields are read at their byte
# offsets and whatever follows is ignored.
# --------------------------------------------------------------------------------------------

OFFSET_TIME, OFFSET_Q_TARGET, OFFSET_Q_ACTUAL, OFFSET_QD_ACTUAL = 4, 12, 252, 300
OFFSET_TOOL_VECTOR, OFFSET_ROBOT_MODE, OFFSET_SAFETY_MODE = 444, 756, 812
MIN_PACKET_LEN = 1044
# No version comes close; a larger header means the peer is not the real-time interface.
MAX_PACKET_LEN = 4096

ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING",
               3: "POWER_OFF", 4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
               8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
ROBOT_MODE_RUNNING, SAFETY_MODE_NORMAL = 7, 1

SERVOJ_LOOKAHEAD_RANGE = (0.03, 0.2)  # s, URScript's allowed range for servoj
SERVOJ_GAIN_RANGE = (100.0, 2000.0)
MAX_SERVO_HZ = 500.0  # the e-Series control rate; a CB3 runs at 125 Hz
MOVEJ_ACCEL = 1.0  # rad/s^2 for reset(): gentle, the speed is max_joint_speed
STOPJ_ACCEL = 2.0  # rad/s^2: stops from 0.5 rad/s within a quarter second


class UR5Error(RuntimeError):
    """The real arm cannot be commanded (see the subclasses for the specific causes)."""


class SafetyStop(UR5Error):
    """The controller's safety mode is not NORMAL (protective or emergency stop, reduced mode, ...)."""


class FollowingError(UR5Error):
    """A joint fell further behind its command than ``max_following_error`` (blocked, overloaded, or
    slowed by the pendant's speed slider)."""


class WatchdogTimeout(UR5Error):
    """No state packet arrived for longer than the watchdog period."""


class ConnectionLost(UR5Error):
    """The TCP connection to the controller is gone; nothing more is sent on it."""


@dataclass(frozen=True)
class RobotState:
    """The fields of one real-time packet that the driver uses, in the controller's units."""

    time: float  # s since the controller started
    q_target: np.ndarray  # [6] rad, the controller's own joint setpoint
    q_actual: np.ndarray  # [6] rad
    qd_actual: np.ndarray  # [6] rad/s
    tool_vector: np.ndarray  # [6] the pendant's TCP (includes its TCP offset): position + rotation vector
    robot_mode: int
    safety_mode: int


def split_packets(buf: bytearray) -> list[bytes]:
    """Remove every complete packet from the front of ``buf`` and return them in order; a trailing
    partial packet stays in ``buf`` for the next ``recv``."""
    packets = []
    while len(buf) >= 4:
        (n,) = struct.unpack_from(">i", buf)
        if not MIN_PACKET_LEN <= n <= MAX_PACKET_LEN:
            raise ValueError(f"buf: packet header says {n} bytes, expected {MIN_PACKET_LEN}.."
                             f"{MAX_PACKET_LEN} (is this the real-time port 30003?)")
        if len(buf) < n:
            break
        packets.append(bytes(buf[:n]))
        del buf[:n]
    return packets


def parse_state(packet: bytes) -> RobotState:
    """Read one real-time packet (its length header included) into a ``RobotState``."""
    if len(packet) < MIN_PACKET_LEN:
        raise ValueError(f"packet must be at least {MIN_PACKET_LEN} bytes, got {len(packet)}")
    (n,) = struct.unpack_from(">i", packet)
    if n != len(packet):
        raise ValueError(f"packet header says {n} bytes but the packet has {len(packet)}")

    def six(offset):
        return np.array(struct.unpack_from(">6d", packet, offset))

    def one(offset):
        return struct.unpack_from(">d", packet, offset)[0]

    def mode(offset, name):
        # A mode is a small whole number sent as a double; round() of Inf would raise OverflowError.
        value = one(offset)
        if not (value.is_integer() and abs(value) < 2**31):
            raise ValueError(f"{name} {value!r} is not a whole number")
        return int(value)

    state = RobotState(time=one(OFFSET_TIME), q_target=six(OFFSET_Q_TARGET),
                       q_actual=six(OFFSET_Q_ACTUAL), qd_actual=six(OFFSET_QD_ACTUAL),
                       tool_vector=six(OFFSET_TOOL_VECTOR), robot_mode=mode(OFFSET_ROBOT_MODE, "robot mode"),
                       safety_mode=mode(OFFSET_SAFETY_MODE, "safety mode"))
    # A NaN joint would flow straight into a servoj target.
    if not all(np.all(np.isfinite(v)) for v in (state.time, state.q_target, state.q_actual,
                                                   state.qd_actual, state.tool_vector)):
        raise ValueError("packet contains NaN or Inf")
    return state


def check_ready(state: RobotState) -> None:
    """Raise unless the arm may be commanded: safety mode NORMAL and robot mode RUNNING."""
    if state.safety_mode != SAFETY_MODE_NORMAL:
        name = SAFETY_MODES.get(state.safety_mode, "UNKNOWN")
        raise SafetyStop(f"safety mode {name} ({state.safety_mode}), not NORMAL: no motion is sent. "
                         "Clear it on the teach pendant; this driver never unlocks a protective stop.")
    if state.robot_mode != ROBOT_MODE_RUNNING:
        name = ROBOT_MODES.get(state.robot_mode, "UNKNOWN")
        raise UR5Error(f"robot mode {name} ({state.robot_mode}), not RUNNING: power the arm on and "
                       "release the brakes on the pendant (e-Series: and select Remote Control)")


def _script_joints(q) -> str:
    # Fixed point, never an exponent; 1e-10 rad is far below the encoders' resolution.
    return "[" + ", ".join(f"{v:.10f}" for v in q) + "]"


def _stop_at_exit(ref) -> None:
    arm = ref()
    if arm is not None:
        arm._stop()


class UR5Socket:
    """A UR5 over TCP with ``UR5Sim``'s ``reset() / observe() / step(chunk)`` (see the module doc).

    ``host`` is the controller's IP; ``port`` its real-time interface (30003). A chunk row is held
    ``1 / control_hz`` s and is streamed as ``servo_hz / control_hz`` ``servoj`` ticks. ``max_joint_speed``
    (rad/s, at most ``MAX_JOINT_SPEED``) bounds every joint's commanded step per tick. ``image_fn()``
    returns uint8 ``[V, H, W, 3]`` for ``Observation.images`` (without it the images are an empty
    ``[0, 0, 0, 3]`` array); ``gripper_fn(closed: bool)`` runs when a row's gripper command crosses
    0.5 (default: ``set_tool_digital_out(0, closed)`` as a URScript secondary program).
    ``home`` is the joint pose ``reset()`` moves to; ``workspace`` ``[[x, y, z]_min, [x, y, z]_max]``
    (m, base frame) bounds the ``tool0`` position of every commanded q. ``lookahead_time`` and
    ``gain`` go to ``servoj``; ``watchdog`` (s, default 5 servo periods) is the longest tolerated gap
    between state packets; ``connect_timeout`` (s) bounds connecting, the first packet and a blocked
    send. ``max_following_error`` (rad) is the furthest any joint may be from its last command while
    a chunk streams (FollowingError beyond it): servoj runs about ``lookahead_time`` behind its
    target, ~0.05 rad at the default 0.5 rad/s and 0.1 s, so the default 0.1 rad leaves twice that
    and stops a blocked arm within a fifth of a second at full speed; it must exceed
    ``max_joint_speed * (lookahead_time + 2 / servo_hz)``. ``clamp_count`` counts the joint values
    the safety clamp changed since ``reset()``.
    """

    def __init__(self, host: str, port: int = 30003, control_hz: float = 10, servo_hz: float = 125,
                 max_joint_speed: float = 0.5, image_fn=None, gripper_fn=None, *, home=None,
                 workspace=None, lookahead_time: float = 0.1, gain: float = 300,
                 watchdog: float | None = None, connect_timeout: float = 5.0, max_following_error: float = 0.1):
        if not 0 < servo_hz <= MAX_SERVO_HZ:
            raise ValueError(f"servo_hz must be in (0, {MAX_SERVO_HZ}], got {servo_hz}")
        if not 0 < control_hz <= servo_hz:
            raise ValueError(f"control_hz must be in (0, servo_hz={servo_hz}], got {control_hz}")
        if not 0 < max_joint_speed <= MAX_JOINT_SPEED:
            raise ValueError(f"max_joint_speed must be in (0, {MAX_JOINT_SPEED:.4f}] rad/s, got {max_joint_speed}")
        if not SERVOJ_LOOKAHEAD_RANGE[0] <= lookahead_time <= SERVOJ_LOOKAHEAD_RANGE[1]:
            raise ValueError(f"lookahead_time must be in {SERVOJ_LOOKAHEAD_RANGE} s, got {lookahead_time}")
        if not SERVOJ_GAIN_RANGE[0] <= gain <= SERVOJ_GAIN_RANGE[1]:
            raise ValueError(f"gain must be in {SERVOJ_GAIN_RANGE}, got {gain}")
        watchdog = 5.0 / servo_hz if watchdog is None else watchdog
        if not watchdog > 0:
            raise ValueError(f"watchdog must be > 0 s, got {watchdog}")
        lag = max_joint_speed * (lookahead_time + 2.0 / servo_hz)
        if not max_following_error > lag:
            raise ValueError(f"max_following_error must exceed servoj's lag at max_joint_speed, {lag:.3f} rad "
                             f"(max_joint_speed * (lookahead_time + 2 / servo_hz)), got {max_following_error}")
        if workspace is not None:
            try:
                box = np.asarray(workspace, dtype=np.float64)
            except ValueError:  # ragged
                box = np.empty(0)
            if box.shape != (2, 3) or not np.all(box[0] < box[1]):
                raise ValueError("workspace must be [[x, y, z]_min, [x, y, z]_max] (m) with min < max, "
                                 f"got {workspace!r}")
            workspace = box
        self.host, self.port = host, port
        self.control_hz, self.servo_hz, self.max_joint_speed = control_hz, servo_hz, max_joint_speed
        self.lookahead_time, self.gain, self.watchdog = lookahead_time, gain, watchdog
        self.max_following_error = max_following_error
        self.workspace = workspace
        self.image_fn = image_fn
        self.gripper_fn = self._tool_digital_out if gripper_fn is None else gripper_fn
        self.home = None if home is None else self._check_goal(home, "home")
        self.clamp_count = 0

        self._gripper_closed = None  # unknown until the first command
        self._last_cmd = None  # the last servoj q, and when the step that sent it ended (monotonic s)
        self._stream_end = 0.0
        self._cond = threading.Condition()
        self._state, self._count, self._stamp, self._error = None, 0, 0.0, None
        self._lost = self._closed = False
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as e:
            raise UR5Error(f"cannot connect to {host}:{port}: {e}") from e
        # servoj lines are tiny and time-critical: no Nagle batching.
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reader = threading.Thread(target=self._read_loop, name=f"ur5-rt-{host}:{port}", daemon=True)
        self._reader.start()
        try:
            self._next_state(timeout=connect_timeout)
        except UR5Error as e:
            self._shutdown()
            raise UR5Error(f"no real-time state from {host}:{port} within {connect_timeout} s "
                           f"(is it a UR controller's port 30003?): {e}") from e
        # A weak reference: the exit hook must not keep a forgotten driver alive; close() removes it.
        self._atexit = functools.partial(_stop_at_exit, weakref.ref(self))
        atexit.register(self._atexit)

    # ---- state ------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        """Read packets until the connection ends or one cannot be read; the error then reaches
        every later call (and stops a streaming step at its next tick)."""
        buf = bytearray()
        try:
            while True:
                try:
                    data = self._sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    raise ConnectionLost(f"{self.host}:{self.port} closed the connection")
                buf += data
                try:
                    packets = split_packets(buf)
                except ValueError as e:
                    raise UR5Error(f"{self.host}:{self.port} does not speak the real-time interface: {e}") from e
                try:
                    states = [parse_state(p) for p in packets]
                except ValueError as e:
                    raise UR5Error(f"bad state packet from {self.host}:{self.port}: {e}; no more motion "
                                   "is commanded") from e
                if states:  # only the newest state matters; every packet was still checked
                    with self._cond:
                        self._state, self._stamp = states[-1], time.monotonic()
                        self._count += 1
                        self._cond.notify_all()
        except UR5Error as e:  # ConnectionLost included
            error = e
        except OSError as e:
            error = ConnectionLost(f"connection to {self.host}:{self.port} failed: {e}")
        except Exception as e:  # anything else would end this thread silently and look like a stall
            error = UR5Error(f"reading the state from {self.host}:{self.port} failed: {e!r}")
        with self._cond:
            if not self._closed:
                self._error = error
                self._lost = isinstance(error, ConnectionLost)
            self._cond.notify_all()

    def _next_state(self, timeout: float | None = None) -> RobotState:
        """The first packet to arrive after this call (so never a stale one)."""
        if self._closed:
            raise UR5Error(f"the connection to {self.host}:{self.port} was closed")
        timeout = self.watchdog if timeout is None else timeout
        with self._cond:
            count = self._count
            self._cond.wait_for(lambda: self._error is not None or self._count > count, timeout)
            if self._error is not None:
                raise self._error
            if self._count == count:
                raise WatchdogTimeout(f"no state packet from {self.host}:{self.port} for {timeout:.3f} s")
            return self._state

    def _live_state(self) -> RobotState:
        """The newest state, checked, without waiting: once per servo tick. While streaming, also
        the following error: how far each joint is from the last servoj target."""
        with self._cond:
            error, state, age = self._error, self._state, time.monotonic() - self._stamp
        if error is not None:
            raise error
        if age > self.watchdog:
            raise WatchdogTimeout(f"no state packet from {self.host}:{self.port} for {age:.3f} s "
                                  f"(watchdog {self.watchdog:.3f} s): motion stopped")
        check_ready(state)
        if self._last_cmd is not None:
            behind = np.abs(self._last_cmd - state.q_actual)
            j = int(np.argmax(behind))
            if behind[j] > self.max_following_error:
                raise FollowingError(f"joint {JOINT_NAMES[j]} is {behind[j]:.4f} rad from its command "
                                     f"(max_following_error {self.max_following_error} rad): the arm is "
                                     "blocked, overloaded or slowed on the pendant; motion stopped")
        return state

    @property
    def state(self) -> RobotState:
        """The newest packet as the controller sent it (q_target, qd_actual, its own TCP ...)."""
        with self._cond:
            return self._state

    # ---- commands ---------------------------------------------------------------------------

    def _send(self, script: str) -> None:
        if self._closed:
            raise UR5Error(f"the connection to {self.host}:{self.port} was closed")
        if self._lost:
            raise self._error
        try:
            self._sock.sendall((script + "\n").encode("ascii"))
        except OSError as e:
            self._lost = True
            self._error = ConnectionLost(f"sending to {self.host}:{self.port} failed: {e}")
            raise self._error from e

    def _stop(self) -> None:
        """stopj, unless the connection is gone or closed (``_send`` refuses: nothing more may be sent)."""
        with contextlib.suppress(UR5Error):
            self._send(f"stopj({STOPJ_ACCEL})")

    @contextlib.contextmanager
    def _stop_on_error(self):
        try:
            yield
        except BaseException:  # KeyboardInterrupt included: Ctrl-C must stop the arm
            self._last_cmd = None
            self._stop()
            raise

    def _tool_digital_out(self, closed: bool) -> None:
        # A secondary ("sec") program runs beside the primary one instead of replacing it, so the
        # servoj stream is not interrupted.
        self._send(f"sec gripper():\n  set_tool_digital_out(0, {bool(closed)})\nend")

    def _set_gripper(self, closed: bool) -> None:
        if closed != self._gripper_closed:
            self.gripper_fn(closed)
            self._gripper_closed = closed

    def _check_goal(self, q, name: str) -> np.ndarray:
        q = _as_joints(q, name)
        if q.shape != (6,):
            raise ValueError(f"{name} must have shape [6], got {q.shape}")
        if np.any(q < JOINT_LIMITS[:, 0]) or np.any(q > JOINT_LIMITS[:, 1]):
            raise ValueError(f"{name} {q.tolist()} is outside JOINT_LIMITS")
        self._check_workspace(q[None], name)
        return q

    def _check_workspace(self, qs: np.ndarray, name: str) -> None:
        if self.workspace is None:
            return
        pos = forward_kinematics(qs)[:, :3, 3]
        bad = np.flatnonzero(np.any((pos < self.workspace[0]) | (pos > self.workspace[1]), -1))
        if len(bad):
            raise ValueError(f"{name} takes tool0 to {pos[bad[0]].round(4).tolist()}, outside the "
                             f"workspace box {self.workspace.tolist()}; nothing was commanded")

    def _plan(self, q0: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Servo ticks for a chunk: (safe q [N, 6], chunk row of each tick [N], clamped values)."""
        k = len(targets)
        # Row r is reached at (r + 1) / control_hz along straight lines from the previous row; tick
        # i, sent at i / servo_hz, commands the point of that path at (i + 1) / servo_hz.
        n = int(np.ceil(k * self.servo_hz / self.control_hz - 1e-9))
        t = np.minimum(np.arange(1, n + 1) / self.servo_hz, k / self.control_hz)
        knots = np.vstack([q0, targets])
        path = np.stack([np.interp(t, np.arange(k + 1) / self.control_hz, knots[:, j]) for j in range(6)], -1)
        # When this clamps, the command follows the path at the speed limit and the arm arrives
        # late: the chunk still lasts its duration and ends short of its target.
        safe, clamped = limit_targets(q0, path, self.max_joint_speed / self.servo_hz)
        rows = np.minimum(np.floor(np.arange(n) * self.control_hz / self.servo_hz + 1e-9).astype(int), k - 1)
        return safe, rows, clamped

    # ---- the UR5Sim interface ---------------------------------------------------------------

    def observe(self) -> Observation:
        """Joint state from the next packet, ``tcp`` = tool0 from ``forward_kinematics`` (the
        controller's own TCP, with the pendant's offset, is ``state.tool_vector``), ``gripper`` =
        the last command (this interface has no gripper feedback; 0 before the first),
        ``time`` = the controller's clock."""
        state = self._next_state()
        if self.image_fn is None:
            images = np.zeros((0, 0, 0, 3), np.uint8)
        else:
            images = np.asarray(self.image_fn())
            if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
                raise ValueError(f"image_fn must return uint8 [V, H, W, 3], got {images.dtype} {images.shape}")
        return Observation(images=images, joints=state.q_actual.copy(), gripper=float(bool(self._gripper_closed)),
                           tcp=tcp_pose(state.q_actual), time=state.time)

    def reset(self, seed=None, *, q=None, timeout: float = 30.0, tol: float = 0.01) -> Observation:
        """``movej`` to ``q`` (default ``home``) at ``max_joint_speed``, open the gripper, and wait
        until every joint is within ``tol`` rad of it and slower than ``tol`` rad/s (UR5Error after
        ``timeout`` s). ``seed`` is accepted for ``UR5Sim``'s signature; a real scene is reset by hand.
        The path between poses is the controller's joint-space line: the workspace box checks only
        the goal."""
        if q is None and self.home is None:
            raise ValueError("reset needs a goal: pass home= to UR5Socket or q= to reset()")
        goal = self.home if q is None else self._check_goal(q, "q")
        with self._stop_on_error():
            check_ready(self._next_state())
            self._last_cmd, self.clamp_count = None, 0
            self._send(f"movej({_script_joints(goal)}, a={MOVEJ_ACCEL}, v={self.max_joint_speed})")
            self._set_gripper(False)
            deadline = time.monotonic() + timeout
            while True:
                state = self._next_state()
                check_ready(state)
                if np.all(np.abs(state.q_actual - goal) < tol) and np.all(np.abs(state.qd_actual) < tol):
                    break
                if time.monotonic() > deadline:
                    raise UR5Error(f"reset: the arm did not reach {goal.round(4).tolist()} within {timeout} s")
        return self.observe()

    def step(self, chunk) -> Observation:
        """Stream a ``[K, 7]`` chunk (six absolute joint targets in rad + gripper in [0, 1]) as
        servoj ticks, each row held ``1 / control_hz`` s, then return the observation."""
        with self._stop_on_error():
            chunk = check_chunk(chunk)
            state = self._next_state()
            check_ready(state)
            # Right after a step the stream goes on from the last command (no backward jump while
            # the arm lags it); after a longer pause the last one-tick servoj program has ended, the
            # controller has stopped the arm, and motion resumes from where it actually is.
            if self._last_cmd is not None and time.monotonic() - self._stream_end < self.watchdog:
                q0 = self._last_cmd
            else:
                q0, self._last_cmd = state.q_actual, None  # the old command is no longer followed
            if np.any(q0 < JOINT_LIMITS[:, 0]) or np.any(q0 > JOINT_LIMITS[:, 1]):
                raise UR5Error(f"the arm is at {q0.round(4).tolist()}, outside JOINT_LIMITS: "
                               "move it inside (reset(), or the pendant) before streaming")
            ticks, rows, clamped = self._plan(q0, chunk[:, :6])
            self._check_workspace(ticks, "chunk")
            self.clamp_count += clamped
            period = 1.0 / self.servo_hz
            deadline = time.monotonic()
            for q, row in zip(ticks, rows):
                _sleep_until(deadline)
                self._live_state()
                self._send(f"servoj({_script_joints(q)}, 0, 0, {period:.6f}, {self.lookahead_time:g}, {self.gain:g})")
                self._last_cmd = q
                self._set_gripper(bool(chunk[row, 6] >= 0.5))
                # Absolute deadlines, so sleep overshoot does not accumulate; but a tick that ran
                # late never lets the next follow within half a period (no burst of catch-up steps).
                deadline = max(deadline + period, time.monotonic() + period / 2)
            _sleep_until(deadline)
            self._stream_end = deadline
            self._live_state()  # a stop during the last tick still raises
        return self.observe()

    def close(self) -> None:
        """``stopj`` (if the connection is still up), then close the socket. Idempotent."""
        if self._closed:
            return
        self._stop()
        atexit.unregister(self._atexit)
        self._shutdown()

    def _shutdown(self) -> None:
        with self._cond:
            self._closed = True
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._reader.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> UR5Socket:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _sleep_until(deadline: float) -> None:
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)


# --------------------------------------------------------------------------------------------
# Command line: benchmark, pictures, expert success, demonstration collection.
# --------------------------------------------------------------------------------------------

# MuJoCo's default <quality> (what a model without our settings gets): 4096^2 shadow map, 4x MSAA.
_DEFAULT_QUALITY = {"shadowsize": 4096, "offsamples": 4, "numslices": 28, "numstacks": 16}


def sim_speed(task: str = "laptop", size: int = 64, cameras=("front", "wrist"), steps: int = 200) -> dict:
    """Seconds per rendered frame and per control step (physics + every view), measured side by side
    with this module's fast visual settings and with MuJoCo's defaults: ``{label: (render, step)}``."""
    rows = {}
    for label in ("fast (ours)", "MuJoCo default"):
        env = UR5Sim(task, image_size=size, cameras=cameras, seed=0)
        if label != "fast (ours)":
            env.set_visual_quality(**_DEFAULT_QUALITY)
        row = np.append(env.home, 0.0)[None]
        env.step(row)  # warm up the GL context
        n = max(1, steps // (1 if label == "fast (ours)" else 20))  # the default is slow
        start = time.perf_counter()
        for _ in range(n):
            env.observe()
        render = (time.perf_counter() - start) / (n * len(cameras))
        start = time.perf_counter()
        for _ in range(n):
            env.step(row)
        rows[label] = (render, (time.perf_counter() - start) / n)
    return rows


def _bench(args) -> None:
    rows = sim_speed(args.task, args.size, args.cameras, args.steps)  # sets the GL defaults it reports
    print(f"task {args.task}, {args.size}x{args.size}, cameras {' '.join(args.cameras)}, {args.steps} control steps "
          f"at 10 Hz ({round(1 / (10 * TIMESTEP))} physics steps each); {os.environ['MUJOCO_GL']}, "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}")
    print(f"{'settings':16s} {'render ms/frame':>16s} {'frames/s':>9s} {'step+render ms':>15s} {'frames/s/view':>14s}")
    for label, (render, step) in rows.items():
        print(f"{label:16s} {1e3 * render:16.2f} {1 / render:9.0f} {1e3 * step:15.2f} {1 / step:14.0f}")
    (fr, fs), (dr, ds) = rows.values()
    print(f"speed-up: render x{dr / fr:.0f}, step+render x{ds / fs:.0f}")


def _snapshot(args) -> None:
    from PIL import Image
    os.makedirs(args.out, exist_ok=True)
    for task in args.tasks:
        env = UR5Sim(task, image_size=args.size, cameras=("front",), seed=0)
        path = os.path.join(args.out, f"task_{task}.png")
        Image.fromarray(env.reset(args.seed).images[0]).save(path)
        print(f"{path}: {env.instruction!r} (seed {args.seed})")


def _experts(args) -> None:
    print(f"{args.episodes} seeds from {args.seed0}; success after at most max_chunks chunks of {CHUNK} steps")
    print(f"{'task':8s} {'expert':>8s} {'do-nothing':>11s} {'chunks':>7s} {'max_chunks':>11s} {'s/episode':>10s} "
          f"{'clamps':>7s}")
    for task in args.tasks:
        env = UR5Sim(task, seed=0)
        seeds = range(args.seed0, args.seed0 + args.episodes)
        start, failed, chunks, clamps = time.perf_counter(), [], [], 0
        for seed in seeds:
            ep = record_episode(env, expert_policy(env), seed)
            if not ep["success"]:
                failed.append(seed)
            chunks.append(len(ep["actions"]) / CHUNK)
            clamps += env.clamp_count
        wall = (time.perf_counter() - start) / args.episodes
        idle = sum(record_episode(env, hold_policy, seed)["success"] for seed in seeds)
        print(f"{task:8s} {1 - len(failed) / args.episodes:8.0%} {idle / args.episodes:11.0%} {np.mean(chunks):7.1f} "
              f"{env.max_chunks:11d} {wall:10.2f} {clamps:7d}" + (f"  failed: {failed}" if failed else ""), flush=True)


def _collect(args) -> None:
    count = DEMOS[args.task] if args.episodes is None else args.episodes
    start = time.perf_counter()
    episodes = collect(args.task, count, args.seed0, "expert", args.size, args.cameras)
    wall = time.perf_counter() - start
    save_episodes(args.out, episodes)
    wins = sum(ep["success"] for ep in episodes)
    print(f"{args.out}: {count} {args.task} demonstrations ({wins} successful) in {wall:.1f} s")


def main(argv=None) -> None:
    import argparse
    parser = argparse.ArgumentParser(prog="python ur5.py", description="The simulated UR5 and its four tasks.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench", help="frames per second, fast visual settings vs MuJoCo's defaults")
    p.add_argument("--task", choices=TASKS, default="laptop", help="scene (default laptop)")
    p.add_argument("--size", type=int, default=64, help="image height and width (default 64)")
    p.add_argument("--cameras", nargs="+", choices=CAMERAS, default=["front", "wrist"],
                   help="views rendered each step (default front wrist)")
    p.add_argument("--steps", type=int, default=400, help="control steps timed with the fast settings (default 400)")
    p.set_defaults(run=_bench)
    p = sub.add_parser("snapshot", help="one front-camera PNG per task: OUT/task_<name>.png")
    p.add_argument("--out", default="docs", help="folder (default docs)")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default all four)")
    p.add_argument("--size", type=int, default=256, help="image height and width (default 256)")
    p.add_argument("--seed", type=int, default=0, help="reset seed of the pictured scene (default 0)")
    p.set_defaults(run=_snapshot)
    p = sub.add_parser("experts", help="expert and do-nothing success rates per task")
    p.add_argument("--episodes", type=int, default=50, help="seeds per task (default 50)")
    p.add_argument("--seed0", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default all four)")
    p.set_defaults(run=_experts)
    p = sub.add_parser("collect", help="record expert demonstrations into one npz file")
    p.add_argument("--task", choices=TASKS, required=True, help="task")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: the paper's count for the task)")
    p.add_argument("--seed0", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--size", type=int, default=64, help="image height and width (default 64)")
    p.add_argument("--cameras", nargs="+", choices=CAMERAS, default=["front", "wrist"],
                   help="views recorded (default front wrist)")
    p.add_argument("--out", required=True, help="npz path")
    p.set_defaults(run=_collect)
    args = parser.parse_args(argv)
    args.run(args)


if __name__ == "__main__":
    main()
