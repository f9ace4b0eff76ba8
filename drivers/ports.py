"""Opening ports by URL and reading them from one thread per port, surviving unplugs.

Every port is named by a URL string from the fleet configuration and opened through
``serial.serial_for_url`` (field-practice.md 1.1): a device path (``/dev/serial/by-id/...``,
a pty), ``socket://host:port``, ``loop://``, ``spy://PATH?file=...``, ``rfc2217://``, ...
Serial ports are opened with ``exclusive=True`` (an advisory ``flock`` on POSIX, 1.3), so a
second copy of the service fails with a clear :class:`PortBusyError`. Non-serial sources
(MAVLink ``udpin:``/``udpout:``/``tcp:``) plug in through :func:`register_source`.

:class:`PortReader` owns one port in one thread: it stamps each read with
``time.monotonic_ns()`` on arrival, hands ``(data, host_time_ns)`` to a callback, and after an
unplug (``SerialException``, ``OSError``, EOF) closes the port and reopens it with a capped
exponential backoff, waiting for the (possibly re-pointed) path to come back (1.6). It logs
one line when an outage starts and one when it ends, never one per retry.
"""

from __future__ import annotations

import importlib.util
import logging
import pkgutil
import re
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

import serial

log = logging.getLogger(__name__)


class PortError(serial.SerialException):
    """A port could not be used; the message names the URL."""


class PortBusyError(PortError):
    """The port is exclusively locked by another opener (another process or reader)."""


class ByteSource(Protocol):
    """What a reader needs of an opened port: pyserial objects and registered sources."""

    def read(self, size: int = 1) -> bytes:
        """Return up to ``size`` bytes; ``b""`` on timeout."""
        ...

    def write(self, data: bytes) -> int | None:
        """Send bytes to the device."""
        ...

    def close(self) -> None:
        """Release the port."""
        ...


# URL prefix -> opener(url, baudrate) for sources that are not pyserial URLs.
_SOURCES: dict[str, Callable[[str, int], Any]] = {}


def register_source(prefix: str, opener: Callable[[str, int], Any]) -> None:
    """Route URLs starting with ``prefix`` (e.g. ``"udpin:"``) to ``opener(url, baudrate)``.

    The opened object must provide ``read(n) -> bytes`` (``b""`` on timeout, an exception on
    loss of the source), ``write(b)`` and ``close()``. A later registration of the same prefix
    replaces the earlier one.
    """
    if not prefix:
        raise ValueError("register_source: empty prefix")
    _SOURCES[prefix] = opener


_SCHEME = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*):(//)?")


def url_problem(url: str) -> str | None:
    """Why :func:`open_port` can never open ``url``, judged by its form alone (no I/O), or
    None. A ``NAME:`` prefix that no source registered (``udp:`` for ``udpin:``) and a
    ``NAME://`` scheme that pyserial has no handler for would otherwise be taken for a file
    name and retried for ever; a path (``/dev/...``, ``ttyACM0``) is never refused here."""
    import drivers.net_sources  # noqa: F401  (registers udpin:, udpout:, tcp:, tlog:)

    if url.startswith(tuple(_SOURCES)):
        return None
    m = _SCHEME.match(url)
    if m is None:
        return None
    scheme = m.group(1).lower()
    known = ", ".join(sorted(_SOURCES))
    if m.group(2):  # pyserial: serial.urlhandler.protocol_<scheme>
        try:  # (a dotted scheme names a submodule of a package that is not there)
            found = importlib.util.find_spec(f"serial.urlhandler.protocol_{scheme}")
        except (ImportError, ValueError):
            found = None
        if found is not None:
            return None
        import serial.urlhandler

        handlers = sorted(
            m.name.removeprefix("protocol_")
            for m in pkgutil.iter_modules(serial.urlhandler.__path__)
            if m.name.startswith("protocol_")
        )
        return f"unknown URL scheme {scheme}:// (pyserial's: {', '.join(handlers)}; or {known})"
    return f"unknown URL prefix {m.group(1)}: (known: {known}; pyserial URLs are NAME://...)"


def open_port(url: str, baudrate: int = 921600, timeout_s: float = 0.05) -> ByteSource:
    """Open a port by URL; serial ports exclusively, with a read timeout of ``timeout_s``.

    Raises :class:`PortBusyError` when another opener holds the exclusive lock and
    :class:`PortError` (a ``serial.SerialException``) for any other failure to open.
    """
    for prefix, opener in _SOURCES.items():
        if url.startswith(prefix):
            return opener(url, baudrate)
    try:
        # pyserial's URL handlers accept ``exclusive`` and ignore it where it does not apply
        # (loop://, socket://); native POSIX ports take a flock.
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s, exclusive=True)
    except serial.SerialException as exc:
        if "exclusively lock" in str(exc):
            raise PortBusyError(
                f"{url}: port is already open by another reader (exclusive lock held); "
                "is a second copy of relpose running?"
            ) from exc
        raise PortError(f"{url}: cannot open port: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise PortError(f"{url}: cannot open port: {exc}") from exc


def oldest_in_flight_ns(readers: Iterable[PortReader]) -> int | None:
    """The oldest :attr:`PortReader.in_flight_ns` of ``readers`` (monotonic), or None."""
    return min((t for r in readers if (t := r.in_flight_ns) is not None), default=None)


class PortReader:
    """One port, one thread: read, stamp, deliver, and reopen after an unplug.

    ``on_chunk(data, host_time_ns)`` is called from the reader thread for every non-empty read
    with ``time.monotonic_ns()`` taken when the read returned. ``on_state(name, connected)`` is
    called on every connect and every loss of the port (not when :meth:`stop` closes it).
    An exception raised by a callback is logged (once
    per kind) and counted in ``callback_errors``; it does not end the thread.

    A port that opens and is lost again within ``stable_s`` without delivering a byte (a
    flapping link, a server that accepts and closes) backs off like one that cannot be opened:
    the delay keeps doubling up to the cap, and the loss is logged once until a connection
    works again.

    When ``frames_probe`` is given (a callable returning the decoder's running count of valid
    frames), a port that delivers bytes for ``no_frame_timeout_s`` without the count advancing
    is reported once with a hint (wrong baud rate or output frame setting); ``stats()`` then
    shows ``no_frame_warning=True`` until a frame arrives.
    """

    def __init__(
        self,
        url: str,
        on_chunk: Callable[[bytes, int], None],
        *,
        baudrate: int = 921600,
        name: str = "",
        on_state: Callable[[str, bool], None] | None = None,
        backoff_s: tuple[float, float] = (0.1, 2.0),
        read_timeout_s: float = 0.05,
        read_size: int = 65536,
        no_frame_timeout_s: float = 5.0,
        frames_probe: Callable[[], int] | None = None,
        stable_s: float = 1.0,
    ) -> None:
        self._stable_s = float(stable_s)
        if backoff_s[0] <= 0 or backoff_s[1] < backoff_s[0]:
            raise ValueError(f"backoff_s must be 0 < first <= cap, got {backoff_s}")
        self.url = url
        self.name = name or url
        # A read stamped but not yet delivered: set before its stamp is taken, cleared once
        # on_chunk returned, so a consumer closing epochs on its clock can stay behind it.
        self.in_flight_ns: int | None = None
        self._on_chunk = on_chunk
        self._on_state = on_state
        self._baudrate = baudrate
        self._backoff_s = backoff_s
        self._read_timeout_s = read_timeout_s
        self._read_size = read_size
        self._no_frame_timeout_ns = int(no_frame_timeout_s * 1e9)
        self._frames_probe = frames_probe
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: Any = None
        self._port_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._logged_callback_errors: set[str] = set()
        self._stats: dict[str, Any] = {
            "opens": 0,
            "outages": 0,
            "open_failures": 0,
            "bytes": 0,
            "chunks": 0,
            "connected": False,
            "last_rx_ns": None,
            "callback_errors": 0,
            "no_frame_warning": False,
            "last_error": None,
        }

    # -- public API ---------------------------------------------------------------------------

    def start(self) -> None:
        """Start the reader thread (it opens the port itself, retrying until it can)."""
        if self._thread is not None:
            raise RuntimeError(f"{self.name}: PortReader already started")
        self._thread = threading.Thread(target=self._run, name=f"port:{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the port; returns within about one read timeout."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("%s: reader thread did not stop within %.2f s", self.name, timeout_s)

    @staticmethod
    def stop_all(readers: Iterable[PortReader], timeout_s: float) -> None:
        """Stop several readers within ``timeout_s`` in all: every stop is asked for first,
        then the threads are joined against one deadline (a reader stuck in a connect
        timeout must not cost each of the others its own wait)."""
        readers = list(readers)
        for reader in readers:
            reader.request_stop()
        deadline = time.monotonic() + timeout_s
        for reader in readers:
            reader.stop(timeout_s=max(deadline - time.monotonic(), 0.0))

    def request_stop(self) -> None:
        """Ask the thread to stop without waiting (several readers stop together)."""
        self._stop.set()
        with self._port_lock:
            port = self._port
        cancel = getattr(port, "cancel_read", None)
        if cancel is not None:
            try:
                cancel()
            except Exception:  # the port may be half-closed after an unplug
                log.debug("%s: cancel_read failed", self.name, exc_info=True)

    def write(self, data: bytes) -> None:
        """Send bytes to the device (thread-safe); :class:`PortError` when not connected."""
        with self._port_lock:
            if self._port is None:
                raise PortError(f"{self.name}: cannot write, port {self.url} is not connected")
            self._port.write(data)

    def stats(self) -> dict[str, Any]:
        """A snapshot of the counters: opens, outages, open_failures, bytes, chunks, connected,
        last_rx_ns, callback_errors, no_frame_warning, last_error."""
        with self._stats_lock:
            return dict(self._stats)

    @property
    def alive(self) -> bool:
        """Whether the reader thread is running."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> PortReader:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- thread -------------------------------------------------------------------------------

    def _set(self, **values: Any) -> None:
        with self._stats_lock:
            self._stats.update(values)

    def _run(self) -> None:
        delay_s = self._backoff_s[0]
        down_since: float | None = None  # monotonic seconds when the current outage began
        attempts = 0
        first = True
        flapping = False  # the port was lost within stable_s of opening
        while not self._stop.is_set():
            try:
                port = open_port(self.url, self._baudrate, self._read_timeout_s)
            except Exception as exc:
                attempts += 1
                self._set(open_failures=self._stats["open_failures"] + 1, last_error=str(exc))
                if down_since is None:
                    down_since = time.monotonic()
                    if first:
                        log.warning("%s: cannot open %s (%s); retrying", self.name, self.url, exc)
                elif attempts == 1 and not first:  # an outage's first failed reopen: why
                    log.info(  # exc names the port
                        "%s: cannot reopen yet (%s); retrying with backoff up to %.1f s",
                        self.name,
                        exc,
                        self._backoff_s[1],
                    )
                self._stop.wait(delay_s)
                delay_s = min(delay_s * 2.0, self._backoff_s[1])
                continue
            if down_since is not None and not first and not flapping:
                log.info(
                    "%s: reconnected to %s after %.1f s (%d attempts)",
                    self.name,
                    self.url,
                    time.monotonic() - down_since,
                    attempts + 1,
                )
            elif down_since is not None and first:
                log.info("%s: opened %s after %d attempts", self.name, self.url, attempts + 1)
            first = False
            down_since = None
            attempts = 0
            opened_at = time.monotonic()
            bytes_at_open = self._stats["bytes"]
            with self._port_lock:
                self._port = port
            self._set(opens=self._stats["opens"] + 1, connected=True)
            self._notify_state(True)
            try:
                error = self._read_loop(port)
            except Exception as exc:  # a bug here must lose the port, not the thread
                log.exception("%s: reading %s failed", self.name, self.url)
                error = f"{type(exc).__name__}: {exc}"
            with self._port_lock:
                self._port = None
            try:
                port.close()
            except Exception:
                log.debug("%s: close failed", self.name, exc_info=True)
            self._set(connected=False)
            if error is None:  # stop requested: closed, not lost (no disconnect to report)
                break
            self._notify_state(False)
            self._set(outages=self._stats["outages"] + 1, last_error=error)
            down_since = time.monotonic()
            worked = self._stats["bytes"] > bytes_at_open
            if worked or down_since - opened_at >= self._stable_s:  # start the backoff over
                delay_s = self._backoff_s[0]
                flapping = False
                log.warning("%s: lost %s (%s); reopening with backoff", self.name, self.url, error)
            elif not flapping:
                flapping = True
                log.warning(
                    "%s: %s is lost again as soon as it opens (%s); backing off up to %.1f s",
                    self.name,
                    self.url,
                    error,
                    self._backoff_s[1],
                )
            self._stop.wait(delay_s)
            if flapping:
                delay_s = min(delay_s * 2.0, self._backoff_s[1])

    def _read_loop(self, port: Any) -> str | None:
        """Read until stop (returns None) or loss of the port (returns the reason)."""
        # on the type: on a pyserial port, hasattr reads the property, whose ioctl raises
        # OSError when the device has just gone (that would end the thread, not the port)
        has_in_waiting = hasattr(type(port), "in_waiting")
        probe = self._frames_probe
        frames_seen = self._probe_frames(probe)
        if frames_seen is None:
            probe, frames_seen = None, 0
        unframed_since_ns: int | None = None  # first byte after the last frame progress
        unframed_bytes = 0
        while not self._stop.is_set():
            try:
                if has_in_waiting:
                    data = port.read(min(port.in_waiting, self._read_size) or 1)
                else:
                    data = port.read(self._read_size)
            except Exception as exc:  # SerialException, OSError, EOFError from an unplug
                return f"{type(exc).__name__}: {exc}"
            if not data:
                continue
            self.in_flight_ns = time.monotonic_ns()  # no later than the stamp below
            now_ns = time.monotonic_ns()
            with self._stats_lock:
                self._stats["bytes"] += len(data)
                self._stats["chunks"] += 1
                self._stats["last_rx_ns"] = now_ns
            try:
                self._on_chunk(data, now_ns)
            except Exception as exc:
                self._callback_failed("on_chunk", exc)
            finally:
                self.in_flight_ns = None
            if probe is None:
                continue
            frames = self._probe_frames(probe)
            if frames is None:  # the probe failed: no diagnosis from here on
                probe = None
                continue
            if frames != frames_seen:
                frames_seen = frames
                unframed_since_ns = None
                unframed_bytes = 0
                if self._stats["no_frame_warning"]:
                    log.info("%s: valid frames again on %s", self.name, self.url)
                    self._set(no_frame_warning=False)
                continue
            if unframed_since_ns is None:
                unframed_since_ns = now_ns
            unframed_bytes += len(data)
            if (
                not self._stats["no_frame_warning"]
                and now_ns - unframed_since_ns >= self._no_frame_timeout_ns
            ):
                log.warning(
                    "%s: %d bytes but no valid frame for %.0f s: wrong baud rate or wrong "
                    "output frame setting?",
                    self.name,
                    unframed_bytes,
                    self._no_frame_timeout_ns / 1e9,
                )
                self._set(no_frame_warning=True)
        return None

    def _notify_state(self, connected: bool) -> None:
        if self._on_state is None:
            return
        try:
            self._on_state(self.name, connected)
        except Exception as exc:
            self._callback_failed("on_state", exc)

    def _probe_frames(self, probe: Callable[[], int] | None) -> int | None:
        """The probe's frame count (0 without a probe); None if it raised (logged once, as
        a callback's): a probe must not end the reader thread."""
        if probe is None:
            return 0
        try:
            return probe()
        except Exception as exc:
            self._callback_failed("frames_probe", exc)
            return None

    def _callback_failed(self, which: str, exc: Exception) -> None:
        with self._stats_lock:
            self._stats["callback_errors"] += 1
        key = f"{which}:{type(exc).__name__}"
        if key not in self._logged_callback_errors:
            self._logged_callback_errors.add(key)
            log.exception("%s: %s callback raised; continuing", self.name, which)
