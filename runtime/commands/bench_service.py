"""``relpose bench replay`` and ``relpose bench latency``: the service's speed.

- replay: a simulated session (default: the paper's test case 2, 3 robots x 4 nodes, 50 Hz,
  10 minutes) pushed through :class:`runtime.session.Session` as fast as possible, with the
  fusion stages in a second process as ``relpose replay`` does (``--jobs``; its start is in the
  session's construction, not timed); ``realtime_factor`` = session duration / wall time
  (simulation time excluded).
- latency: the same kind of session played in real time into pty fake devices, read by a
  ``relpose run`` subprocess that sends its estimates over UDP; latency = arrival of an epoch's
  estimate on the UDP socket − completion of the write of the epoch's last byte to its pty
  (:func:`epoch_latencies_ms` says which byte that is). Both sides use CLOCK_MONOTONIC, which
  Linux shares between processes. The service writes each stage as soon as it is computed:
  ``latency_ms_*`` is the window's T̂, ``pf_latency_ms_*`` the final stage's, which follows it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.fake import FakeSerialDevice
from runtime.commands.argtypes import nonnegative_int, positive_float
from runtime.commands.host_load import HostLoad
from runtime.commands.jobs import add_jobs_argument, resolve_jobs
from runtime.experiments.stages import percentiles
from runtime.session import Session
from sim.scenario import load_scenario
from sim.session import simulate, write_session


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay speed of a simulated session (realtime factor)")
    p.add_argument("--scenario", default="paper_tc2")
    p.add_argument("--duration", type=positive_float, default=600.0, help="session length, s")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    add_jobs_argument(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=bench_replay)
    m = sub.add_parser("memory", help="resident memory of relpose replay over a long session")
    m.add_argument("--scenario", default="paper_tc2")
    m.add_argument("--minutes", type=positive_float, default=60.0, help="simulated session length")
    m.add_argument("--sample-s", type=positive_float, default=2.0, help="wall time between samples")
    m.add_argument("--seed", type=nonnegative_int, default=0)
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=bench_memory)
    q = sub.add_parser("latency", help="bytes on ptys to estimate on UDP, through relpose run")
    q.add_argument("--scenario", default="paper_tc2")
    q.add_argument("--seconds", type=positive_float, default=20.0, help="how long to play")
    q.add_argument("--seed", type=nonnegative_int, default=0)
    q.add_argument("--service-log", help="keep the service's log in this file")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=bench_latency)


def _time_ordered(session) -> list[tuple[str, int, bytes]]:
    chunks = [(t, name, data) for name, d in session.devices.items() for t, data in d.chunks]
    chunks.sort(key=lambda c: c[0])
    return [(name, t, data) for t, name, data in chunks]


def bench_replay(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario).with_duration(args.duration)
    sim = simulate(scenario, seed=args.seed)
    chunks = _time_ordered(sim)
    jobs = resolve_jobs(args.jobs)
    children0 = _children_cpu_s()
    session = Session(sim.fleet_config("/dev/null"), fusion_process=jobs == 2)
    host = HostLoad()
    start = time.perf_counter()
    cpu0 = time.process_time()
    try:
        estimates = session.feed_all(chunks)
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu0  # this process's
        epochs = session.epochs()
    finally:
        session.close()
    fusion_cpu = _children_cpu_s() - children0  # the fusion process's (reaped by the close)
    result = {
        "scenario": scenario.name,
        "duration_s": scenario.duration_s,
        "robots": len(scenario.robots),
        "chunks": len(chunks),
        "epochs": epochs,
        "estimates": len(estimates),
        "jobs": jobs,
        "wall_s": wall,
        "cpu_s": cpu,
        "fusion_process_cpu_s": fusion_cpu if jobs == 2 else None,
        "realtime_factor": scenario.duration_s / wall,
        "ms_per_epoch": 1e3 * wall / max(epochs, 1),
        **host.report(),
    }
    _print(result, args.json, "realtime factor {realtime_factor:.1f} ({ms_per_epoch:.2f} ms/epoch)")
    return 0


def _children_cpu_s() -> float:
    """User + system CPU seconds of this process's reaped children."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _rss_mib(pid: int | str = "self") -> float | None:
    """Resident memory of a process (MiB), None once it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, IndexError, ValueError):
        return None


def bench_memory(args: argparse.Namespace) -> int:
    """Resident memory of ``relpose replay`` over one continuous simulated session of
    ``--minutes`` (written to a recording first, then replayed as fast as possible in a
    child process, one core, sampled every ``--sample-s`` of wall time). The child reads the
    recording as a stream, so its memory is the service pipeline's: the decoders, the
    batcher, the window, the particle filters. (Before stop 23 the bench replayed one short
    segment back to back in its own process: the joins moved the robots, so the window
    restarted there and freed what it held, and the simulation's own memory hid the rest.)"""
    scenario = load_scenario(args.scenario).with_duration(args.minutes * 60.0)
    with tempfile.TemporaryDirectory(prefix="relpose-bench-memory-") as tmp:
        sim = simulate(scenario, seed=args.seed)
        recording, fleet = write_session(sim, Path(tmp) / "session")
        del sim
        cmd = [sys.executable, "-m", "runtime.cli", "replay", str(recording), "--config",
               str(fleet), "--out", str(Path(tmp) / "est.csv"), "--no-progress", "--jobs", "1",
               "--seed", str(args.seed)]  # fmt: skip
        start = time.perf_counter()
        child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        samples: list[tuple[float, float]] = []  # (wall s, RSS MiB)
        while child.poll() is None:
            rss = _rss_mib(child.pid)
            if rss is not None:
                samples.append((time.perf_counter() - start, rss))
            time.sleep(args.sample_s)
        wall = time.perf_counter() - start
        stderr = child.stderr.read() if child.stderr else ""
    if child.returncode != 0 or not samples:
        print(f"relpose bench memory: the replay failed:\n{stderr[-2000:]}", file=sys.stderr)
        return 1
    rss = [round(m, 2) for _, m in samples]
    half = rss[len(rss) // 2 :]
    result = {
        "simulated_minutes": args.minutes,
        "replay_wall_s": wall,
        "sample_s": args.sample_s,
        "rss_mib": rss,
        "rss_mib_first": rss[0],
        "rss_mib_max": max(rss),
        "rss_growth_mib_over_second_half": half[-1] - half[0],
    }
    _print(
        result,
        args.json,
        "replay RSS max {rss_mib_max:.1f} MiB; {rss_growth_mib_over_second_half:+.1f} MiB over "
        "the second half of {simulated_minutes:g} simulated minutes",
    )
    return 0


def bench_latency(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario).with_duration(args.seconds + 2.0)
    with tempfile.TemporaryDirectory(prefix="relpose-bench-") as tmp:
        tmpdir = Path(tmp)
        sim = simulate(scenario, seed=args.seed, device_dir=tmpdir / "dev")
        (tmpdir / "dev").mkdir()
        devices = {n: FakeSerialDevice(tmpdir / "dev" / n) for n in sim.devices}
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(0.2)
        outputs = {"udp": f"127.0.0.1:{rx.getsockname()[1]}", "stages": ["window", "pf"]}
        config = replace(sim.fleet_config(tmpdir / "dev"), outputs=outputs)
        (tmpdir / "fleet.yaml").write_text(config.to_yaml())
        log_path = Path(args.service_log) if args.service_log else tmpdir / "service.log"
        log = log_path.open("w")  # a file, not a pipe nobody reads: logging never blocks
        proc = subprocess.Popen(
            [sys.executable, "-m", "runtime.cli", "run", "--config", str(tmpdir / "fleet.yaml")],
            stdout=subprocess.DEVNULL,
            stderr=log,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        writes: list[int] = []  # monotonic ns when each chunk's write completed
        written_by: list[str] = []  # the device of each write
        received: dict[str, list[tuple[int, int]]] = {"window": [], "pf": []}  # (rx ns, t_ns)

        def listen() -> None:
            while proc.poll() is None or not stop.is_set():
                try:
                    data = rx.recv(65536)
                except TimeoutError:
                    if stop.is_set():
                        return
                    continue
                now = time.monotonic_ns()
                for e in json.loads(data)["estimates"]:
                    received[e["stage"]].append((now, round(e["t_s"] * 1e9)))

        stop = threading.Event()
        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        time.sleep(2.0)  # let the service open its ports
        host = HostLoad()
        chunks = _time_ordered(sim)
        t_first = chunks[0][1]
        # the simulated session is ~10^5 objects: a full collection over them (75-150 ms)
        # would stall this process's listener and be read as the service's latency
        gc.collect()
        gc.freeze()
        try:
            start = time.monotonic_ns()
            for name, t, data in chunks:
                due = start + (t - t_first)
                delay = (due - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                devices[name].write(data)
                writes.append(time.monotonic_ns())
                written_by.append(name)
                if (t - t_first) / 1e9 > args.seconds:
                    break
            time.sleep(0.5)
        finally:
            gc.unfreeze()  # (when called in-process, e.g. by the tests)
        stop.set()
        proc.terminate()
        proc.wait(timeout=10)
        log.close()
        listener.join(timeout=2)
        for dev in devices.values():
            dev.close()
    ranging = {d.name for d in config.devices if d.driver == "linktrack"}
    period = sim_period_ns(scenario)
    lat = epoch_latencies_ms(writes, written_by, ranging, received["window"], period)
    lat_pf = epoch_latencies_ms(writes, written_by, ranging, received["pf"], period)
    result = {
        "scenario": scenario.name,
        "seconds": args.seconds,
        "estimates_received": sum(len(r) for r in received.values()),
        "epochs_measured": int(lat.size),
        **_percentiles("latency_ms", lat),
        **_percentiles("pf_latency_ms", lat_pf),
        # other processes and the hypervisor stretch the pipeline's wall time: keep them beside
        **host.report(),
    }
    text = {k: "n/a" if v is None else f"{v:.2f}" for k, v in result.items() if "latency" in k}
    _print(
        result if args.json else result | text,
        args.json,
        "latency p50 {latency_ms_p50} ms, p99 {latency_ms_p99} ms (window); "
        "pf p50 {pf_latency_ms_p50} ms, p99 {pf_latency_ms_p99} ms",
    )
    return 0 if lat.size else 1


def _percentiles(prefix: str, lat: np.ndarray) -> dict[str, float | None]:
    p = percentiles(lat) if lat.size else dict.fromkeys(("p50", "p99", "max"))
    return {f"{prefix}_{k}": p[k] for k in ("p50", "p99", "max")}


def sim_period_ns(scenario) -> int:
    return round(1e9 / scenario.uwb.rate_hz)


def epoch_latencies_ms(
    writes_ns: list[int],
    write_devices: list[str],
    ranging_devices: set[str],
    received: list[tuple[int, int]],
    period_ns: int,
) -> np.ndarray:
    """Per epoch ``(t - period, t]``: first arrival of its estimate − the write that completed it.

    The service closes an epoch once every ranging node has delivered a frame in it, or at its
    end for a node whose frame slipped past it (runtime/batching.py). So the epoch's last byte
    is the latest, over the ranging devices, of the write that completed the device's first
    frame in the epoch (a frame: chunks of one device less than a quarter period apart); for a
    device without a frame in the epoch, the last write of any device up to ``t``. Writes made
    after that, such as the next epoch's frames written while the service computed, are not the
    epoch's last byte. An estimate that arrived before that byte is measured from the last write
    before its arrival.
    """
    writes = np.asarray(writes_ns, dtype=np.int64)
    devices = np.asarray(write_devices)
    frame_ends: dict[str, np.ndarray] = {}
    for name in ranging_devices:
        times = writes[devices == name]
        last_chunk = np.append(np.diff(times) > period_ns // 4, True)[: times.size]
        frame_ends[name] = times[last_chunk]
    first: dict[int, int] = {}
    for now, t_ns in received:
        first.setdefault(t_ns, now)
    out = []
    for t_ns, now in first.items():
        start_ns = t_ns - period_ns
        lo, hi = np.searchsorted(writes, [start_ns, t_ns], side="right")
        if hi <= lo:
            continue  # nothing written in the epoch
        last_before_end = int(writes[hi - 1])  # counts for a device whose frame slipped
        completed = 0
        for ends in frame_ends.values():
            k = np.searchsorted(ends, start_ns, side="right")
            in_epoch = k < ends.size and ends[k] <= t_ns
            completed = max(completed, int(ends[k]) if in_epoch else last_before_end)
        if not frame_ends:
            completed = last_before_end
        if completed > now:  # the service did not wait for it
            completed = int(writes[max(np.searchsorted(writes, now, side="right") - 1, lo)])
            if completed > now:
                continue  # closed by the clock before any of its data was written
        out.append((now - completed) / 1e6)
    return np.array(out)


def _print(result: dict, as_json: bool, fmt: str) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        print(fmt.format(**result))
