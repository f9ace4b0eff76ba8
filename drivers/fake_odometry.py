"""Fake odometry devices: an autopilot on a pty or over UDP, and a wheel-encoder board on a pty.

Each fake samples a planar trajectory (a callable ``t_s -> (x_m, y_m, theta_rad)`` in the
project convention) at a fixed rate and emits the bytes a real device would: MAVLink 2 from
:class:`drivers.mavlink_odometry.MavlinkOdometryEncoder` (any of the three message sets, with a
1 Hz HEARTBEAT), or ``$ODPOS``/``$ODTCK`` sentences of ``docs/odometry-serial.md``. The pty
variants reuse :class:`drivers.fake.FakeSerialDevice` (``path``, ``unplug()``, ``replug()``);
the UDP variant sends one packet per datagram to a ``udpin`` listener, as PX4 SITL does.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Self

from drivers.fake import FakeSerialDevice
from drivers.mavlink_odometry import MavlinkOdometryEncoder
from drivers.serial_odometry import (
    encode_pose_sentence,
    encode_ticks_sentence,
    pose_between,
    wheel_travel,
)

PoseFn = Callable[[float], tuple[float, float, float]]


@dataclass(frozen=True)
class SquarePath:
    """A closed square driven forward at ``speed_mps`` with turns in place at ``turn_rate``.

    ``clockwise=True`` turns right (seen from above) at every corner, ``False`` turns left.
    Callable: ``path(t_s) -> (x_m, y_m, theta_rad)``; the pose holds at the end.
    """

    side_m: float = 1.0
    speed_mps: float = 0.5
    turn_rate_radps: float = 1.0
    clockwise: bool = False
    laps: int = 1

    @property
    def duration_s(self) -> float:
        """Time to drive all laps."""
        leg = self.side_m / self.speed_mps + (math.pi / 2) / self.turn_rate_radps
        return 4 * self.laps * leg

    def __call__(self, t_s: float) -> tuple[float, float, float]:
        leg_drive = self.side_m / self.speed_mps
        leg_turn = (math.pi / 2) / self.turn_rate_radps
        leg = leg_drive + leg_turn
        t = min(max(t_s, 0.0), self.duration_s)
        n = min(int(t // leg), 4 * self.laps - 1)
        tau = t - n * leg
        sign = -1.0 if self.clockwise else 1.0
        heading = sign * (math.pi / 2) * (n % 4)
        # corner n of the square, reached by n legs
        x = y = 0.0
        for k in range(n % 4):
            h = sign * (math.pi / 2) * k
            x += self.side_m * math.cos(h)
            y += self.side_m * math.sin(h)
        d = min(tau, leg_drive) * self.speed_mps
        x += d * math.cos(heading)
        y += d * math.sin(heading)
        turn = max(0.0, tau - leg_drive) * self.turn_rate_radps
        theta = heading + sign * min(turn, math.pi / 2)
        return x, y, math.remainder(theta, 2 * math.pi)


def sample_times(duration_s: float, rate_hz: float, t0_s: float = 0.0) -> list[float]:
    """Epoch times t0, t0 + 1/rate, ... and ``t0 + duration_s`` itself (the end of the path)."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    n = math.floor(duration_s * rate_hz + 1e-9)
    times = [t0_s + k / rate_hz for k in range(n + 1)]
    if duration_s - n / rate_hz > 1e-9:
        times.append(t0_s + duration_s)
    return times


class _PtyFake(ABC):
    """Shared pty machinery: a device, a path and timed playback of epoch chunks."""

    def __init__(self, duration_s: float, link_path: str | os.PathLike[str] | None) -> None:
        self.duration_s = duration_s
        self.device = FakeSerialDevice(link_path)

    @property
    def path(self) -> str:
        """What a driver opens."""
        return self.device.path

    def unplug(self) -> None:
        """Pull the cable."""
        self.device.unplug()

    def replug(self) -> None:
        """Plug back in (new pty; the symlink, if any, re-pointed)."""
        self.device.replug()

    def close(self) -> None:
        """Unplug for good."""
        self.device.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def chunks(self, t_start_s: float, t_end_s: float) -> Iterator[tuple[int, bytes]]:
        """(time_ns, bytes) of the epochs in [t_start_s, t_end_s]."""

    def play(self, t_start_s: float = 0.0, t_end_s: float | None = None, speed: float = 1.0) -> int:
        """Write the epochs in [t_start_s, t_end_s] with their timing divided by ``speed``
        (``math.inf``: as fast as the host reads); returns the bytes written."""
        end = self.duration_s if t_end_s is None else t_end_s
        return self.device.play(self.chunks(t_start_s, end), speed=speed)


class FakeAutopilot(_PtyFake):
    """A pty posing as an autopilot UART that streams MAVLink 2 odometry along ``path``.

    ``reset_times_s``: the ODOMETRY ``reset_counter`` is incremented at each of these times.
    """

    def __init__(
        self,
        path: PoseFn,
        duration_s: float,
        *,
        message_set: str = "odometry",
        rate_hz: float = 50.0,
        system_id: int = 1,
        component_id: int = 1,
        wheel_base_m: float | None = None,
        reset_times_s: Sequence[float] = (),
        heartbeat_hz: float = 1.0,
        link_path: str | os.PathLike[str] | None = None,
    ) -> None:
        super().__init__(duration_s, link_path)
        self.trajectory = path
        self.rate_hz = rate_hz
        self.encoder = MavlinkOdometryEncoder(
            message_set, system_id, component_id, wheel_base_m=wheel_base_m
        )
        self._resets = sorted(reset_times_s)
        self._hb_every = max(1, round(rate_hz / heartbeat_hz)) if heartbeat_hz > 0 else 0

    def epoch(self, t_s: float) -> list[bytes]:
        """The MAVLink packets of the epoch at ``t_s`` (heartbeat included when due)."""
        x, y, th = self.trajectory(t_s)
        reset = sum(1 for r in self._resets if r <= t_s)
        packets = self.encoder.encode_messages(t_s, x, y, th, reset_counter=reset)
        if self._hb_every and round(t_s * self.rate_hz) % self._hb_every == 0:
            packets.insert(0, self.encoder.heartbeat())
        return packets

    def chunks(self, t_start_s: float, t_end_s: float) -> Iterator[tuple[int, bytes]]:
        """One chunk per epoch in [t_start_s, t_end_s]."""
        for t in sample_times(t_end_s - t_start_s, self.rate_hz, t_start_s):
            yield round(t * 1e9), b"".join(self.epoch(t))


class UdpFakeAutopilot:
    """The UDP variant: sends each MAVLink packet as one datagram to ``target`` (host, port).

    ``run()`` paces the epochs in real time (divided by ``speed``) and returns the number of
    odometry epochs sent; ``start()``/``join()`` run it in a thread.
    """

    def __init__(
        self,
        path: PoseFn,
        duration_s: float,
        target: tuple[str, int],
        *,
        message_set: str = "odometry",
        rate_hz: float = 50.0,
        system_id: int = 1,
        component_id: int = 1,
        wheel_base_m: float | None = None,
    ) -> None:
        self.trajectory = path
        self.duration_s = duration_s
        self.target = target
        self.rate_hz = rate_hz
        self.encoder = MavlinkOdometryEncoder(
            message_set, system_id, component_id, wheel_base_m=wheel_base_m
        )
        self.epochs_sent = 0
        self.datagrams_sent = 0
        self.late_epochs = 0
        self.start_monotonic_s: float | None = None  # when run() began: epoch t is due then + t
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def run(self, speed: float = 1.0) -> int:
        """Send all epochs; returns the number of odometry epochs sent."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            start = self.start_monotonic_s = time.monotonic()
            for t in sample_times(self.duration_s, self.rate_hz):
                if self._stop.is_set():
                    break
                if not math.isinf(speed):
                    delay = start + t / speed - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -1.0 / self.rate_hz:
                        self.late_epochs += 1
                if round(t * self.rate_hz) % max(1, round(self.rate_hz)) == 0:
                    sock.sendto(self.encoder.heartbeat(), self.target)
                    self.datagrams_sent += 1
                x, y, th = self.trajectory(t)
                for packet in self.encoder.encode_messages(t, x, y, th):
                    sock.sendto(packet, self.target)
                    self.datagrams_sent += 1
                self.epochs_sent += 1
        return self.epochs_sent

    def start(self, speed: float = 1.0) -> None:
        """Run in a background thread."""
        self._thread = threading.Thread(target=self.run, args=(speed,), daemon=True)
        self._thread.start()

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the background run to end."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def stop(self) -> None:
        """Stop a background run early."""
        self._stop.set()
        self.join()


class FakeWheelBoard(_PtyFake):
    """A pty posing as a wheel-encoder board speaking the ``$ODPOS``/``$ODTCK`` protocol.

    ``mode="pose"`` sends the integrated pose (with v, ω); ``mode="ticks"`` sends cumulative
    encoder counts of a differential drive (``ticks_per_m``, ``wheel_base_m``).
    """

    def __init__(
        self,
        path: PoseFn,
        duration_s: float,
        *,
        mode: str = "pose",
        rate_hz: float = 20.0,
        ticks_per_m: float = 1000.0,
        wheel_base_m: float = 0.3,
        link_path: str | os.PathLike[str] | None = None,
    ) -> None:
        if mode not in ("pose", "ticks"):
            raise ValueError(f"mode: expected 'pose' or 'ticks', got {mode!r}")
        super().__init__(duration_s, link_path)
        self.trajectory = path
        self.mode = mode
        self.rate_hz = rate_hz
        self.ticks_per_m = ticks_per_m
        self.wheel_base_m = wheel_base_m
        self._last: tuple[float, tuple[float, float, float]] | None = None
        self._wheels_m = [0.0, 0.0]

    def sentence(self, t_s: float) -> bytes:
        """The sentence of the epoch at ``t_s`` (stateful: call in time order; a time not
        after the previous one starts over, as a rebooted board does: counts from zero)."""
        if self._last is not None and t_s <= self._last[0]:
            self._last, self._wheels_m = None, [0.0, 0.0]
        pose = self.trajectory(t_s)
        inc = (0.0, 0.0, 0.0)
        dt = 0.0
        if self._last is not None:
            dt = t_s - self._last[0]
            inc = pose_between(self._last[1], pose)
        self._last = (t_s, pose)
        if self.mode == "pose":
            v = inc[0] / dt if dt > 0 else 0.0
            w = inc[2] / dt if dt > 0 else 0.0
            return encode_pose_sentence(t_s, *pose, v=v, omega=w)
        d_left, d_right = wheel_travel(*inc, self.wheel_base_m)
        self._wheels_m[0] += d_left
        self._wheels_m[1] += d_right
        return encode_ticks_sentence(
            t_s,
            round(self._wheels_m[0] * self.ticks_per_m),
            round(self._wheels_m[1] * self.ticks_per_m),
        )

    def chunks(self, t_start_s: float, t_end_s: float) -> Iterator[tuple[int, bytes]]:
        """One sentence per epoch in [t_start_s, t_end_s]."""
        for t in sample_times(t_end_s - t_start_s, self.rate_hz, t_start_s):
            yield round(t * 1e9), self.sentence(t)
