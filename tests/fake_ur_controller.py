"""A stand-in UR controller on 127.0.0.1 for the socket driver's tests.

It speaks the real-time client interface as documented (int32 length, then the fields in the
documented order as big-endian doubles), built here from the field list, not from the driver's
offsets, so the two cross-check. It executes the URScript lines the driver sends (servoj, movej,
stopj, a secondary program setting a tool output), moves its joints toward the last target at a
bounded speed (0: an arm that is blocked), and logs every line with its arrival time. Events
(protective stop, stalled stream, dropped connection, a corrupt robot mode) fire on the n-th servoj
line so tests do not race the clock.
"""
from __future__ import annotations

import contextlib
import re
import select
import socket
import struct
import threading
import time

import numpy as np

# Realtime 5.9 / 3.5+ field order (name, number of doubles); 139 doubles + 4 header bytes = 1116.
FIELDS = [("time", 1), ("q_target", 6), ("qd_target", 6), ("qdd_target", 6), ("i_target", 6),
          ("m_target", 6), ("q_actual", 6), ("qd_actual", 6), ("i_actual", 6), ("i_control", 6),
          ("tool_vector_actual", 6), ("tcp_speed_actual", 6), ("tcp_force", 6),
          ("tool_vector_target", 6), ("tcp_speed_target", 6), ("digital_input_bits", 1),
          ("motor_temperatures", 6), ("controller_timer", 1), ("test_value", 1), ("robot_mode", 1),
          ("joint_modes", 6), ("safety_mode", 1), ("unused_1", 6), ("tool_accelerometer", 3),
          ("unused_2", 6), ("speed_scaling", 1), ("linear_momentum_norm", 1), ("unused_3", 1),
          ("unused_4", 1), ("v_main", 1), ("v_robot", 1), ("i_robot", 1), ("v_actual", 6),
          ("digital_outputs", 1), ("program_state", 1), ("elbow_position", 3),
          ("elbow_velocity", 3), ("safety_status", 1)]


def pack_state(length: int = 1116, **values) -> bytes:
    """One packet of ``length`` bytes: named fields from ``values``, everything else 0. Shorter
    lengths drop trailing fields (older controllers); longer ones append zeros (newer ones)."""
    doubles, index = [], {}
    for name, count in FIELDS:
        index[name] = len(doubles)
        doubles.extend(np.atleast_1d(np.asarray(values.pop(name, np.zeros(count)), float)).tolist())
    assert not values, f"unknown fields {sorted(values)}"
    n = (length - 4) // 8
    doubles = (doubles + [0.0] * n)[:n]
    return struct.pack(f">i{n}d", length, *doubles)


_JOINTS = r"\[([^\]]*)\]"
_SERVOJ = re.compile(rf"servoj\({_JOINTS}, 0, 0, ([0-9.]+), ([0-9.]+), ([0-9.]+)\)")
_MOVEJ = re.compile(rf"movej\({_JOINTS}, a=([0-9.]+), v=([0-9.]+)\)")
_STOPJ = re.compile(r"stopj\(([0-9.]+)\)")
_TOOL_OUT = re.compile(r"  set_tool_digital_out\(0, (True|False)\)")
_SEC_START, _SEC_END = "sec gripper():", "end"


def _joints(text: str) -> np.ndarray:
    q = np.array([float(v) for v in text.split(",")])
    assert q.shape == (6,), text
    return q


class FakeURController:
    """Serves one connection. ``lines`` is [(monotonic time, line)], ``malformed`` the lines it
    could not execute. ``on_servoj(n, event)`` arms ``event`` ("protective_stop", "stall", "drop",
    "inf_robot_mode") for the n-th servoj line; ``event_index`` is then the number of lines logged
    up to it."""

    def __init__(self, q0, hz: float = 125, length: int = 1116, speed: float = np.pi,
                 fragment: bool = False, coalesce: int = 1):
        self.q = np.asarray(q0, float).copy()
        self.target = self.q.copy()
        self.qd = np.zeros(6)
        self.speed = self.max_speed = speed
        self.robot_mode, self.safety_mode = 7, 1
        self.tool_out = None
        self.lines, self.malformed = [], []
        self.streaming, self.event_index = True, None
        self._event = (None, None)
        self._servoj_count = 0
        self._hz, self._length, self._fragment, self._coalesce = hz, length, fragment, coalesce
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._done = threading.Event()
        self._servo_until = None
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def on_servoj(self, n: int, event: str) -> None:
        self._event = (n, event)

    def servoj_log(self):
        """[(time, q [6], t, lookahead_time, gain)] for every servoj line received."""
        out = []
        for stamp, line in self.lines:
            m = _SERVOJ.fullmatch(line)
            if m:
                out.append((stamp, _joints(m[1]), float(m[2]), float(m[3]), float(m[4])))
        return out

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=2.0)
        self._server.close()

    # ---- the controller ---------------------------------------------------------------------

    def _serve(self) -> None:
        self._server.settimeout(0.05)
        while not self._done.is_set():
            try:
                conn, _ = self._server.accept()
                break
            except socket.timeout:
                continue
        else:
            return
        with conn, contextlib.suppress(OSError):  # the driver hanging up ends the connection
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            period, pending, inbox = 1.0 / self._hz, [], b""
            self._start = next_t = time.monotonic()
            while not self._done.is_set():
                readable, _, _ = select.select([conn], [], [], max(0.0, next_t - time.monotonic()))
                if readable:
                    data = conn.recv(65536)
                    if not data:
                        return  # the driver closed
                    inbox += data
                    *complete, inbox = inbox.split(b"\n")
                    for line in complete:
                        self._execute(line.decode("ascii"), conn)
                if time.monotonic() < next_t:
                    continue
                next_t += period
                self._move(period)
                if not self.streaming:
                    continue
                pending.append(self._packet())
                if len(pending) >= self._coalesce:
                    self._send(conn, b"".join(pending))
                    pending = []

    def _packet(self) -> bytes:
        return pack_state(self._length, time=time.monotonic() - self._start, q_target=self.target,
                          q_actual=self.q, qd_actual=self.qd, robot_mode=self.robot_mode,
                          safety_mode=self.safety_mode, tool_vector_actual=np.arange(6) * 0.1)

    def _send(self, conn, data: bytes) -> None:
        if not self._fragment:
            conn.sendall(data)
            return
        # Uneven pieces with pauses, so packets straddle the driver's recv() calls.
        sizes, i = (1, 3, 250, 7, 600), 0
        while data:
            conn.sendall(data[:sizes[i % len(sizes)]])
            data, i = data[sizes[i % len(sizes)]:], i + 1
            time.sleep(0.0003)

    def _move(self, dt: float) -> None:
        if self._servo_until is not None and time.monotonic() > self._servo_until:
            # The one-line servoj program has ended: the controller stops the arm where it is.
            self.target, self._servo_until = self.q.copy(), None
        if self.safety_mode == 1 and self.robot_mode == 7:
            step = np.clip(self.target - self.q, -self.speed * dt, self.speed * dt)
        else:
            step = np.zeros(6)
        self.q, self.qd = self.q + step, step / dt

    def _execute(self, line: str, conn) -> None:
        self.lines.append((time.monotonic(), line))
        moving = self.safety_mode == 1 and self.robot_mode == 7  # a stopped arm ignores motion
        if m := _SERVOJ.fullmatch(line):
            if moving:
                self.target, self.speed = _joints(m[1]), self.max_speed
                # It lasts t; two packet periods of slack absorb the sender's jitter.
                self._servo_until = time.monotonic() + float(m[2]) + 2.0 / self._hz
            self._servoj_count += 1
            n, event = self._event
            if self._servoj_count == n:
                self._fire(event, conn)
        elif m := _MOVEJ.fullmatch(line):
            if moving:
                self.target, self.speed = _joints(m[1]), min(float(m[3]), self.max_speed)
                self._servo_until = None
        elif _STOPJ.fullmatch(line):
            self.target, self._servo_until = self.q.copy(), None
        elif m := _TOOL_OUT.fullmatch(line):
            self.tool_out = m[1] == "True"
        elif line not in (_SEC_START, _SEC_END):
            self.malformed.append(line)

    def _fire(self, event: str, conn) -> None:
        self.event_index = len(self.lines)
        if event == "protective_stop":
            self.safety_mode = 3
            self._send(conn, self._packet())  # the controller reports it at once
        elif event == "stall":
            self.streaming = False
        elif event == "drop":
            # Stop talking but keep listening, so anything the driver still sends is logged.
            self.streaming = False
            conn.shutdown(socket.SHUT_WR)
        elif event == "inf_robot_mode":  # a corrupt packet, and every one after it
            self.robot_mode = float("inf")
            self._send(conn, self._packet())
        else:
            raise ValueError(f"event must be protective_stop, stall, drop or inf_robot_mode, got {event!r}")
