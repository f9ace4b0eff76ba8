"""``relpose decode SOURCE`` and ``relpose bench decode``.

SOURCE is a raw byte file, a recording (MCAP, recognised by its magic) or a port URL / device
path. Items are decoded by any driver of :data:`drivers.base.DRIVERS`; with ``--jsonl`` every
item becomes one JSON line on stdout (the driver's ``to_json``), and a summary of the
decoder counters goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import stat
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

from drivers.base import DRIVERS, OptionError, StreamDecoder, make_decoder
from drivers.ports import url_problem
from runtime.commands.argtypes import positive_float, positive_int

log = logging.getLogger("relpose.decode")

RAW_CHUNK_BYTES = 65536


def peer_count(text: str) -> int:
    """Peers per frame for ``bench decode``: 1 to 255 (the frame's count is one byte)."""
    value = positive_int(text)
    if value > 255:
        raise argparse.ArgumentTypeError(f"must be <= 255 (a one-byte count), got {text!r}")
    return value


class _Output:
    """Writes one line per decoded item; remembers a closed stdout (``| head``)."""

    def __init__(self, stream: TextIO, jsonl: bool) -> None:
        self.stream = stream
        self.jsonl = jsonl
        self.closed = False
        self.items = 0

    def emit(self, decoder: StreamDecoder, item: Any, host_time_ns: int, device: str) -> None:
        obj = decoder.to_json(item)
        if device:
            obj = {"device": device, **obj}
        obj["host_time_ns"] = host_time_ns
        line = json.dumps(obj, separators=(",", ":")) if self.jsonl else _readable(obj)
        self.items += 1
        try:
            self.stream.write(line + "\n")
        except BrokenPipeError:
            self.closed = True


def _readable(obj: dict[str, Any]) -> str:
    """One human-readable line: scalar fields as key=value, lists as their length."""
    parts = []
    for key, value in obj.items():
        if key.startswith("reserved"):
            continue
        if isinstance(value, list):
            scalars = all(isinstance(v, int | float) for v in value)
            parts.append(
                f"{key}={value}" if scalars and len(value) <= 8 else f"{key}[{len(value)}]"
            )
        elif isinstance(value, dict):
            parts.append(f"{key}={{...}}")
        else:
            parts.append(f"{key}={value}")
    return " ".join(parts)


def _summary(name: str, decoder: StreamDecoder, extra: dict[str, Any] | None = None) -> None:
    raw = decoder.counters()
    # Per-kind frame counters only where non-zero, to keep the line short.
    counters = {
        k: v for k, v in raw.items() if v or k == "frames_total" or not k.startswith("frames_")
    }
    counters.update(extra or {})
    text = " ".join(f"{k}={v}" for k, v in counters.items())
    print(f"relpose decode: {name}: {text}", file=sys.stderr)
    seen = raw.get("bytes_total", raw.get("bytes", 0))
    if seen and raw.get("frames_total") == 0:
        print(
            f"relpose decode: {name}: {seen} bytes but no valid frame: wrong "
            f"driver ({decoder.driver}), wrong baud rate or wrong output frame setting?",
            file=sys.stderr,
        )


def _options(args: argparse.Namespace) -> dict[str, Any] | None:
    if args.driver_options is None:
        return None
    try:
        options = json.loads(args.driver_options)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--driver-options: not JSON: {exc}") from None
    if not isinstance(options, dict):
        raise ValueError("--driver-options: must be a JSON object")
    return options


def _decoder(driver: str, options: dict[str, Any] | None) -> StreamDecoder:
    """``make_decoder`` with a wrong option name reported as a ValueError naming the driver."""
    try:
        return make_decoder(driver, options)
    except (TypeError, OptionError) as exc:
        raise ValueError(f"driver {driver!r}: --driver-options {options}: {exc}") from None


def _decode_raw(path: str, decoder: StreamDecoder, out: _Output) -> None:
    with open(path, "rb") as fh:
        while not out.closed:
            data = fh.read(RAW_CHUNK_BYTES)
            if not data:
                break
            host_time_ns = time.monotonic_ns()
            for item in decoder.feed(data, host_time_ns):
                out.emit(decoder, item, _item_time(decoder, item, host_time_ns), "")
    finish = getattr(decoder, "finish", None)  # frames still held at the end of the file
    if finish is not None and not out.closed:
        host_time_ns = time.monotonic_ns()
        for item in finish(host_time_ns):
            out.emit(decoder, item, _item_time(decoder, item, host_time_ns), "")
    _summary(path, decoder)


def _item_time(decoder: StreamDecoder, item: Any, host_time_ns: int) -> int:
    """The time of the read that brought ``item`` (a LinkTrack frame held behind an open
    candidate came with an earlier read than the one that released it)."""
    stamp = getattr(decoder, "item_time_ns", None)
    return host_time_ns if stamp is None else stamp(item, host_time_ns)


def _decode_recording(path: str, args: argparse.Namespace, out: _Output) -> None:
    from drivers.recording import RecordingReader, decode_recording

    reader = RecordingReader(path)
    names = list(reader.devices) if not args.device else args.device
    missing = [n for n in names if n not in reader.devices]
    if missing:
        raise ValueError(
            f"{path}: no device {', '.join(missing)} (recorded: {', '.join(reader.devices)})"
        )
    options = _options(args)
    decoders = {}
    for name in names:
        recorded = reader.devices[name]
        driver = args.driver or recorded.driver
        if options is None:  # the recorded options belong to the recorded driver only
            options_now = recorded.options if driver == recorded.driver else {}
        else:
            options_now = options
        decoders[name] = _decoder(driver, options_now)
    # as a replay decodes it: disconnect events marked, held frames stamped with their read
    # and given up at the end
    for device, host_time_ns, item in decode_recording(reader, names, decoders):
        out.emit(decoders[device], item, host_time_ns, device)
        if out.closed:
            break
    for name, decoder in decoders.items():
        _summary(f"{path} [{name}]", decoder)
    if reader.corrupt_chunks or reader.truncated_at:
        print(
            f"relpose decode: {path}: corrupt_chunks={reader.corrupt_chunks} "
            f"truncated_at={reader.truncated_at}",
            file=sys.stderr,
        )


def _decode_port(url: str, args: argparse.Namespace, decoder: StreamDecoder, out: _Output) -> None:
    from drivers.ports import PortReader

    chunks: queue.Queue[tuple[bytes, int]] = queue.Queue()
    stop = False

    def on_term(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    previous = signal.signal(signal.SIGTERM, on_term)
    probe: Callable[[], int] | None = None
    if hasattr(decoder, "frames_total"):
        probe = lambda: decoder.frames_total  # noqa: E731
    port = PortReader(
        url,
        lambda data, t: chunks.put((data, t)),
        baudrate=args.baudrate,
        name=url,
        frames_probe=probe,
    )
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    port.start()
    try:
        while not stop and not out.closed:
            if deadline is not None and time.monotonic() >= deadline:
                break
            try:
                data, host_time_ns = chunks.get(timeout=0.1)
            except queue.Empty:
                continue
            for item in decoder.feed(data, host_time_ns):
                out.emit(decoder, item, host_time_ns, "")
            out.stream.flush()
    except KeyboardInterrupt:
        pass
    finally:
        port.stop()
        signal.signal(signal.SIGTERM, previous)
        while not chunks.empty():  # bytes read before the stop are still decoded
            data, host_time_ns = chunks.get_nowait()
            for item in decoder.feed(data, host_time_ns):
                out.emit(decoder, item, host_time_ns, "")
    stats = port.stats()
    _summary(url, decoder, {k: stats[k] for k in ("opens", "outages") if k in stats})


def source_kind(source: str) -> str:
    """``"file"`` (raw bytes or a recording), or ``"port"`` for a character device, a path under
    /dev (a serial device not plugged in yet: the port reader waits for it, as the service does)
    or a URL; ValueError for anything else (a folder, a missing file, a FIFO, ...)."""
    try:
        mode = os.stat(source).st_mode
    except FileNotFoundError:
        if source.startswith("/dev/") or ":" in source:
            problem = url_problem(source)  # `udp:...` for `udpin:...` would wait for ever
            if problem:
                raise ValueError(f"{source}: {problem}") from None
            return "port"
        raise ValueError(f"{source}: no such file, device or port URL") from None
    except OSError as exc:
        raise ValueError(f"{source}: cannot access: {exc.strerror or exc}") from None
    if stat.S_ISREG(mode):
        return "file"
    if stat.S_ISCHR(mode):
        return "port"
    what = "is a folder" if stat.S_ISDIR(mode) else "is neither a regular file nor a device"
    raise ValueError(
        f"{source}: {what} (expected a byte file, a recording, a serial device or a port URL)"
    )


def _run_decode(args: argparse.Namespace) -> int:
    source = args.source
    out = _Output(sys.stdout, args.jsonl)
    try:
        if source_kind(source) == "file":
            from drivers.recording import MCAP_MAGIC  # mcap only when a file is decoded

            with open(source, "rb") as fh:
                magic = fh.read(len(MCAP_MAGIC))
            if magic == MCAP_MAGIC:
                _decode_recording(source, args, out)
            else:
                _decode_raw(source, _decoder(args.driver or "linktrack", _options(args)), out)
        else:
            decoder = _decoder(args.driver or "linktrack", _options(args))
            _decode_port(source, args, decoder, out)
    except (ValueError, OSError) as exc:
        print(f"relpose decode: error: {exc}", file=sys.stderr)
        return 2
    if out.closed:  # stdout went away (e.g. `| head`): not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose decode``."""
    p = subparsers.add_parser(
        "decode", help="decode a raw byte file, a recording or a port to typed items"
    )
    p.add_argument("source", metavar="SOURCE", help="raw byte file, MCAP recording or port URL")
    p.add_argument(
        "--driver",
        choices=sorted(DRIVERS),
        default=None,
        help="decoder (default: linktrack; recordings: the driver recorded per device)",
    )
    p.add_argument("--jsonl", action="store_true", help="one JSON object per item on stdout")
    p.add_argument(
        "--driver-options",
        metavar="JSON",
        default=None,
        help='decoder options as a JSON object, e.g. \'{"kinds": ["node_frame3"]}\'',
    )
    p.add_argument("--device", action="append", help="recordings: only this device (repeatable)")
    p.add_argument("--baudrate", type=positive_int, default=921600, help="ports: baud rate")
    p.add_argument(
        "--seconds", type=positive_float, default=None, help="ports: stop after this many seconds"
    )
    p.set_defaults(func=_run_decode)


# --------------------------------------------------------------------------------------------
# relpose bench decode


def _bench_stream(megabytes: float, peers: int, seed: int) -> tuple[bytes, int]:
    """A NodeFrame2 stream of at least ``megabytes`` MB with ``peers`` peers per frame."""
    import numpy as np

    from drivers.linktrack import encode_node_frame2

    rng = np.random.default_rng(seed)
    frames = [
        encode_node_frame2(
            i % 8,
            [
                (
                    p,
                    float(rng.uniform(0.2, 30.0)),
                    float(rng.integers(140, 200)) / -2,
                    float(rng.integers(140, 200)) / -2,
                )
                for p in range(peers)
            ],
            local_time_ms=20 * i,
            system_time_ms=20 * i + 7,
        )
        for i in range(2000)
    ]
    block = b"".join(frames)
    copies = max(1, int(megabytes * 1e6 / len(block) + 0.999))
    return block * copies, len(frames) * copies


def _run_bench(args: argparse.Namespace) -> int:
    from drivers.linktrack import NLinkReader

    stream, n_frames = _bench_stream(args.megabytes, args.peers, seed=1)
    step = args.chunk_bytes
    chunks = [stream[o : o + step] for o in range(0, len(stream), step)]
    seconds, cpu_seconds = [], []
    for _ in range(args.repeat):
        reader = NLinkReader()
        decoded = 0
        t0, c0 = time.perf_counter(), time.thread_time()
        for chunk in chunks:
            decoded += len(reader.feed(chunk, 0))
        seconds.append(time.perf_counter() - t0)
        cpu_seconds.append(time.thread_time() - c0)
        if decoded != n_frames:
            print(f"bench decode: decoded {decoded} of {n_frames} frames", file=sys.stderr)
            return 1
    reader = NLinkReader()
    samples = 0
    t0 = time.perf_counter()
    for chunk in chunks:
        for frame in reader.feed(chunk, 0):
            samples += len(reader.measurements(frame, 0))
    with_samples_s = time.perf_counter() - t0
    median_s = statistics.median(seconds)
    median_cpu_s = statistics.median(cpu_seconds)
    result = {
        "target": "decode",
        "frame": "node_frame2",
        "peers_per_frame": args.peers,
        "frame_bytes": len(stream) // n_frames,
        "bytes": len(stream),
        "frames": n_frames,
        "chunk_bytes": step,
        "repeat": args.repeat,
        "median_s": round(median_s, 4),
        "mb_per_s": round(len(stream) / median_s / 1e6, 2),
        "frames_per_s": round(n_frames / median_s, 1),
        "median_cpu_s": round(median_cpu_s, 4),
        "mb_per_s_cpu": round(len(stream) / median_cpu_s / 1e6, 2),
        "mb_per_s_with_range_samples": round(len(stream) / with_samples_s / 1e6, 2),
        "range_samples_per_s": round(samples / with_samples_s, 1),
        "saturated_921600_baud_mb_per_s": 0.0922,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"decode NodeFrame2 x{args.peers} peers: {result['mb_per_s']} MB/s, "
            f"{result['frames_per_s']:.0f} frames/s (median of {args.repeat} x "
            f"{len(stream) / 1e6:.1f} MB in {step}-byte chunks; {result['mb_per_s_cpu']} MB "
            f"per CPU second); with range samples "
            f"{result['mb_per_s_with_range_samples']} MB/s"
        )
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose bench decode``."""
    p = bench_subparsers.add_parser(
        "decode", help="LinkTrack decode throughput on a NodeFrame2 stream (one core)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--megabytes", type=positive_float, default=20.0, help="stream size per repetition"
    )
    p.add_argument(
        "--repeat", type=positive_int, default=5, help="repetitions (the median is reported)"
    )
    p.add_argument("--chunk-bytes", type=positive_int, default=4096, help="bytes per feed() call")
    p.add_argument("--peers", type=peer_count, default=12, help="peers per NodeFrame2 (1 to 255)")
    p.set_defaults(func=_run_bench)
