"""The two halves of an epoch (Eq. 1 | the fusion stages) and the fusion process of replays:
the same estimates and counters as one process, failures surfaced."""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
from pathlib import Path

import numpy as np
import pytest

from runtime.batching import OdometryIncrement
from runtime.commands.bench_pipeline import synthetic_epochs
from runtime.commands.bench_service import _time_ordered
from runtime.commands.jobs import quota_cpus
from runtime.estimator.estimates import PairEstimate
from runtime.estimator.pipeline import Pipeline, PipelineOptions
from runtime.fusion_worker import FusionWorker, FusionWorkerError, fork_available
from runtime.session import Session
from sim.scenario import load_scenario
from sim.session import simulate
from tests.cli import relpose

needs_fork = pytest.mark.skipif(not fork_available(), reason="the fusion process needs fork")

EVERY_STAGE = ("ranging", "window", "tight", "range_pf", "pf", "odometry")


def test_the_two_halves_through_pickle_equal_one_pipeline() -> None:
    """range_epoch → pickle → fuse_stages on a second pipeline gives every stage's estimates
    and, added up, the counters of process(); an epoch out of time order is skipped by both."""
    fleet, epochs = synthetic_epochs(3, 4, 120, np.random.default_rng(3))
    epochs.insert(60, dataclasses.replace(epochs[59], index=999))  # same time: skipped
    jump = dataclasses.replace(epochs[80].odometry["robot2"], discontinuity=True)
    epochs[80] = dataclasses.replace(epochs[80], odometry={**epochs[80].odometry, "robot2": jump})
    options = PipelineOptions(stages=EVERY_STAGE, window=10, particles=100)
    whole, front, back = (Pipeline(fleet, options, seed=7) for _ in range(3))
    expected = [whole.process(e) for e in epochs]
    got = []
    for e in epochs:
        first = front.range_epoch(e)
        if first is None:
            got.append([])
            continue
        ranging, ranged = first
        ranged = pickle.loads(pickle.dumps(ranged))
        got.append(ranging + [x for batch in back.fuse_stages(ranged) for x in batch])
    assert got == expected
    assert {e.stage for batch in got for e in batch} == set(EVERY_STAGE)
    merged = dict(front.diagnostics())
    for key, value in back.diagnostics().items():
        merged[key] = merged.get(key, 0) + value
    assert {k: v for k, v in merged.items() if v} == {
        k: v for k, v in whole.diagnostics().items() if v
    }
    assert whole.counters["epochs_time_not_advancing"] == 1
    assert back.diagnostics()["window.odometry_discontinuities"] == 1


@pytest.fixture(scope="module")
def simulated():
    sim = simulate(load_scenario("paper_tc2").with_duration(12.0), seed=1)
    return sim.fleet_config("/dev/null"), _time_ordered(sim)


@needs_fork
def test_a_session_with_a_fusion_process_equals_one_without(simulated) -> None:
    config, chunks = simulated
    alone = Session(config, seed=4)
    expected = alone.feed_all(chunks)
    split = Session(config, seed=4, fusion_process=True)
    try:
        got = split.feed_all(chunks)
    finally:
        split.close()
    assert len(expected) > 1000 and got == expected
    assert split.diagnostics() == alone.diagnostics()
    assert split.epochs() == alone.epochs() > 500


@needs_fork
def test_a_failure_in_the_fusion_process_is_raised_with_its_traceback(simulated) -> None:
    config, chunks = simulated
    session = Session(config)

    def broken(*args, **kwargs):
        raise ZeroDivisionError("the particle filter broke")

    session.pipeline._pf.step = broken  # the child is forked with it
    session._fusion = FusionWorker(session.pipeline, batch_epochs=4)
    try:
        with pytest.raises(FusionWorkerError, match="the particle filter broke"):
            session.feed_all(chunks)
    finally:
        session.close()


@needs_fork
def test_a_fusion_process_that_dies_is_noticed(simulated) -> None:
    config, chunks = simulated
    session = Session(config, fusion_process=True)
    try:
        session.feed_all(chunks[:2000])
        os.kill(session._fusion._process.pid, signal.SIGKILL)
        with pytest.raises(FusionWorkerError, match="died"):
            session.feed_all(chunks[2000:])
    finally:
        session.close()


@needs_fork
def test_closing_with_epochs_in_flight_lets_the_child_exit_by_itself(simulated) -> None:
    """Closed before a flush (the replay failed, or was interrupted), the child stops without
    waiting for anyone to read the results it still holds: exit code 0, not the kill that
    ends a child stuck writing to a full pipe."""
    config, chunks = simulated
    session = Session(config)
    # one batch of 500 of the 600 epochs: its results (about 0.4 MB) are more than a pipe
    # holds, and nothing reads them after the batch is sent
    worker = session._fusion = FusionWorker(session.pipeline, batch_epochs=500)
    for chunk in chunks:
        session.feed(*chunk)
    assert len(worker._sent) == 1
    session.close()
    assert worker._process.exitcode == 0


def test_what_crosses_between_the_processes_pickles_whole() -> None:
    """The records sent between the halves pickle by constructor arguments: every field,
    non-default values included, survives the round trip."""
    estimate = PairEstimate(7, "a", "b", "pf", 1.0, 2.0, 0.5, tuple(range(9)), ("x",), True)
    increment = OdometryIncrement(np.array([0.1, 0.0, 0.01]), np.eye(3), True, 0.02)
    for record in (estimate, increment):
        back = pickle.loads(pickle.dumps(record))
        assert type(back) is type(record)
        for field in dataclasses.fields(record):
            assert np.array_equal(getattr(back, field.name), getattr(record, field.name))


def test_a_worker_needs_a_fresh_pipeline() -> None:
    fleet, epochs = synthetic_epochs(2, 4, 3, np.random.default_rng(0))
    pipeline = Pipeline(fleet, PipelineOptions(particles=50), seed=0)
    pipeline.process(epochs[0])
    with pytest.raises(ValueError, match="has not run an epoch"):
        FusionWorker(pipeline)


@needs_fork
def test_replay_writes_the_same_csv_with_one_or_two_jobs(tmp_path: Path) -> None:
    proc = relpose("sim", "paper_tc2", "--duration", "6", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    outputs = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"est{jobs}.csv"
        proc = relpose(
            "replay", str(tmp_path / "recording.mcap"), "--out", str(out), "--all-stages",
            "--no-progress", "--jobs", jobs,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        outputs[jobs] = (out.read_bytes(), proc.stderr.split("counters: ")[1])
    assert outputs["1"] == outputs["2"]
    assert outputs["1"][0].count(b"\n") > 600


@pytest.mark.parametrize(
    ("cgroup", "files", "cpus"),
    [
        ("0::/relpose.service\n", {"sys/fs/cgroup/relpose.service/cpu.max": "150000 100000"}, 1.5),
        ("0::/a\n", {"sys/fs/cgroup/a/cpu.max": "max 100000"}, None),
        (
            "4:cpu,cpuacct:/slow\n0::/\n",
            {
                "sys/fs/cgroup/cpu,cpuacct/slow/cpu.cfs_quota_us": "50000",
                "sys/fs/cgroup/cpu,cpuacct/slow/cpu.cfs_period_us": "100000",
            },
            0.5,
        ),
        (
            "1:cpu:/\n",
            {
                "sys/fs/cgroup/cpu/cpu.cfs_quota_us": "-1",
                "sys/fs/cgroup/cpu/cpu.cfs_period_us": "1",
            },
            None,
        ),
        ("1:cpu:/gone\n", {}, None),
    ],
)
def test_the_default_jobs_see_the_cgroup_cpu_quota(tmp_path: Path, cgroup, files, cpus) -> None:
    """A container or unit limited to 1.5 CPUs replays in one process by default."""
    (tmp_path / "proc/self").mkdir(parents=True)
    (tmp_path / "proc/self/cgroup").write_text(cgroup)
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert quota_cpus(tmp_path) == cpus


@needs_fork
def test_the_child_dies_with_its_parent(tmp_path) -> None:
    """A replay killed outright (SIGKILL: ``timeout -s KILL``, the OOM killer) takes its
    fusion process with it; the child holds both ends of its inbox and would otherwise wait
    for a message forever, under PID 1."""
    import subprocess
    import sys
    import time

    script = (
        "import os, signal, sys\n"
        "import numpy as np\n"
        "from runtime.commands.bench_pipeline import synthetic_epochs\n"
        "from runtime.estimator.pipeline import Pipeline, PipelineOptions\n"
        "from runtime.fusion_worker import FusionWorker\n"
        "fleet, _ = synthetic_epochs(2, 4, 3, np.random.default_rng(0))\n"
        "worker = FusionWorker(Pipeline(fleet, PipelineOptions(particles=50), seed=0))\n"
        "print(worker._process.pid, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "child.pid"
    with out.open("w") as f:  # a file, not a pipe: an orphan would hold a pipe open
        proc = subprocess.run([sys.executable, "-c", script], cwd=repo, stdout=f, timeout=120)
    assert proc.returncode == -signal.SIGKILL
    child = Path(f"/proc/{int(out.read_text())}")

    def running() -> bool:  # a zombie (dead, not yet reaped by init) does not count
        try:
            return "State:\tZ" not in (child / "status").read_text()
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10
    while running() and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = running()
    if alive:
        os.kill(int(child.name), signal.SIGKILL)
    assert not alive


@pytest.mark.parametrize("jobs", ["1", pytest.param("2", marks=needs_fork)])
def test_ctrl_c_stops_a_replay_with_a_line_and_whole_rows(tmp_path: Path, jobs: str) -> None:
    """SIGINT during a replay ended it in a KeyboardInterrupt traceback (found in review). It
    now stops with one line and exit 130; the CSV holds whole rows, the first ones of the full
    replay; the fusion process is gone with the replay."""
    import subprocess
    import sys
    import time

    proc = relpose("sim", "paper_tc2", "--duration", "12", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    recording = str(tmp_path / "recording.mcap")
    full = tmp_path / "full.csv"
    proc = relpose("replay", recording, "--out", str(full), "--no-progress", "--jobs", "1")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / f"cut{jobs}.csv"
    child = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "replay", recording, "--out", str(out),
         "--no-progress", "--jobs", jobs],
        cwd=Path(__file__).resolve().parents[1], stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a shell's & ignores it
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not out.exists() or out.read_text().count("\n") < 100:
            assert child.poll() is None and time.monotonic() < deadline, "no rows"
            time.sleep(0.02)
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=30)
    finally:
        child.kill()
    assert child.returncode == 130, err
    assert "Traceback" not in err and f"stopped by SIGINT ({out} holds" in err, err
    rows, expected = out.read_text(), full.read_text()
    assert rows.endswith("\n") and expected.startswith(rows)
    assert 100 <= rows.count("\n") < expected.count("\n")
    lingering = [
        p for p in Path("/proc").iterdir()
        if p.name.isdigit() and str(out).encode() in _cmdline(p)
    ]  # fmt: skip
    assert not lingering


def _cmdline(proc: Path) -> bytes:
    try:
        return (proc / "cmdline").read_bytes()
    except OSError:  # ended meanwhile
        return b""
