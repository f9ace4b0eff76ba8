"""Drive fake devices live: one pty-backed :class:`drivers.fake.FakeSerialDevice` per device.

Each device plays its chunks (from a :class:`sim.session.Session` or a recording) with the
original timing, all devices sharing one start instant so that their relative timing is kept.
A device unplugged meanwhile loses the chunks due while it is out and resumes after replug.
The fake devices sit at ``device_dir/<device name>``, the URLs the session's fleet config
names, so ``relpose run --config fleet.yaml`` reads them like real hardware.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType

from drivers.fake import FakeSerialDevice
from drivers.recording import RecordingReader
from sim.session import Session

log = logging.getLogger(__name__)

Chunks = list[tuple[int, bytes]]


def chunks_from_recording(path: str | Path) -> dict[str, Chunks]:
    """Every device's ``(host_time_ns, bytes)`` chunks of a recording."""
    reader = RecordingReader(path)
    out: dict[str, Chunks] = {name: [] for name in reader.devices}
    for device, t_ns, data in reader.chunks():
        out[device].append((t_ns, data))
    return out


class LiveSimulation:
    """Fake devices playing simulated chunks in real time (or ``speed`` times faster).

    ``start()`` begins playback in one thread per device; ``wait()`` blocks until all are done;
    ``close()`` stops and unplugs every device. ``errors`` collects exceptions of the player
    threads (for example a host that stopped reading).
    """

    def __init__(
        self,
        chunks: Session | Mapping[str, Chunks],
        device_dir: str | Path,
        *,
        speed: float = 1.0,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        if isinstance(chunks, Session):
            chunks = {name: d.chunks for name, d in chunks.devices.items()}
        self.device_dir = Path(device_dir)
        self.device_dir.mkdir(parents=True, exist_ok=True)
        self.speed = speed
        self._chunks = dict(chunks)
        firsts = [c[0][0] for c in self._chunks.values() if c]
        self._t0_ns = min(firsts) if firsts else 0
        self.devices: dict[str, FakeSerialDevice] = {}
        try:
            for name in self._chunks:
                self.devices[name] = FakeSerialDevice(self.device_dir / name)
        except BaseException:  # e.g. out of ptys: the ones opened are closed again
            for dev in self.devices.values():
                dev.close()
            raise
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.errors: dict[str, BaseException] = {}
        self.bytes_written: dict[str, int] = {}
        # when playback begins, CLOCK_MONOTONIC and CLOCK_REALTIME (set by start())
        self.start_mono_ns: int | None = None
        self.start_real_ns: int | None = None

    @property
    def paths(self) -> dict[str, str]:
        """Device name -> the path a driver opens."""
        return {name: dev.path for name, dev in self.devices.items()}

    def _timed(self, chunks: Iterable[tuple[int, bytes]]) -> Iterable[tuple[int, bytes]]:
        # an empty first chunk at the common start keeps the devices' relative timing
        yield self._t0_ns, b""
        for item in chunks:
            if self._stop.is_set():
                return
            yield item

    def _play(self, name: str, start_s: float) -> None:
        try:
            self.bytes_written[name] = self.devices[name].play(
                self._timed(self._chunks[name]),
                speed=self.speed,
                drop_while_unplugged=True,
                start_s=start_s,
                stop=self._stop,
            )
        except (OSError, TimeoutError) as exc:
            if not self._stop.is_set():
                log.warning("fake device %s stopped: %s", name, exc)
                self.errors[name] = exc

    def start(self, lead_s: float = 0.1) -> None:
        """Start playing every device: the first chunk is due ``lead_s`` from now, at
        :attr:`start_mono_ns` (:attr:`start_real_ns` on CLOCK_REALTIME), the same instant for
        every device: map live times back to the recording's with it."""
        start_mono_ns = time.monotonic_ns() + int(lead_s * 1e9)
        self.start_mono_ns = start_mono_ns
        self.start_real_ns = start_mono_ns + time.time_ns() - time.monotonic_ns()
        for name in self._chunks:
            t = threading.Thread(
                target=self._play, args=(name, start_mono_ns / 1e9), name=f"fake-{name}",
                daemon=True,
            )  # fmt: skip
            t.start()
            self._threads.append(t)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for playback to finish; True if every device finished."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)

    def playing(self) -> bool:
        """True while some device still has chunks to play."""
        return any(t.is_alive() for t in self._threads)

    def duration_s(self) -> float:
        """Wall-clock length of the playback at the configured speed."""
        lasts = [c[-1][0] for c in self._chunks.values() if c]
        if not lasts or math.isinf(self.speed):
            return 0.0
        return (max(lasts) - self._t0_ns) / 1e9 / self.speed

    def close(self) -> None:
        """Stop playback and unplug every device."""
        self._stop.set()
        for dev in self.devices.values():
            dev.close()
        for t in self._threads:
            t.join(2.0)

    def __enter__(self) -> LiveSimulation:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
