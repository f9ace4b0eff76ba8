"""The ``relpose`` command line: argument parsing and wiring only.

Each subcommand lives in its own module, which exposes ``register(subparsers)``; benchmark
targets expose ``register_bench(bench_subparsers)``. A module's parser sets ``func``, a
callable taking the parsed namespace and returning the exit code.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import logging
import os
import select
import signal
import sys
from collections.abc import Mapping, Sequence
from typing import NoReturn, TextIO

# Modules that add top-level subcommands, in the order ``relpose --help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "runtime.commands.demo",
    "runtime.commands.run",
    "runtime.commands.replay",
    "runtime.commands.eval",
    "runtime.commands.config_check",
    "runtime.commands.sim",
    "runtime.commands.decode",
    "runtime.commands.experiment",
    "runtime.commands.fleet",
    "runtime.commands.dataset",
    "runtime.commands.calibrate",
)

# Modules that add ``relpose bench <target>`` targets.
BENCH_MODULES: tuple[str, ...] = (
    "runtime.commands.decode",
    "runtime.commands.experiment",
    "runtime.commands.bench_sim",
    "runtime.commands.bench_service",
    "runtime.commands.bench_odometry",
    "runtime.commands.bench_fleet",
    "runtime.commands.bench_pipeline",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the full parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="relpose",
        description="Relative localization of mobile robots with multiple UWB ranging nodes.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    if BENCH_MODULES:
        bench = sub.add_parser("bench", help="measure speed (prints JSON with --json)")
        bench_sub = bench.add_subparsers(dest="target", metavar="TARGET", required=True)
        for name in BENCH_MODULES:
            importlib.import_module(name).register_bench(bench_sub)
    return parser


_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3}


class JournalFormatter(logging.Formatter):
    """Lines for journald: the priority as a ``<N>`` prefix (syslog levels, so that
    ``journalctl -p warning`` finds the warnings) and no time stamp (the journal has its own)."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        priority = _SYSLOG_PRIORITY.get(record.levelno, 2 if record.levelno > 40 else 6)
        return f"<{priority}>{super().format(record)}"


def log_formatter(stream: TextIO, environ: Mapping[str, str]) -> logging.Formatter:
    """The journal's format when ``stream`` is the journal stream systemd gave the service
    (``$JOURNAL_STREAM`` is its ``device:inode``), else time, level, logger and message."""
    try:
        st = os.fstat(stream.fileno())
        journal = environ.get("JOURNAL_STREAM") == f"{st.st_dev}:{st.st_ino}"
    except (OSError, ValueError, AttributeError):  # no real file behind the stream
        journal = False
    if journal:
        return JournalFormatter()
    return logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``relpose`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    words = [a for a in argv if not a.startswith("-")]  # -v is the only top-level option
    command = (
        "run" if words[:1] == ["run"] else "fleet run" if words[:2] == ["fleet", "run"] else None
    )
    if command is not None:
        # A SIGHUP (a log rotation's reopen) would kill the service while it starts (imports,
        # devices: seconds), before its handler is in: held until then (runtime/commands/run.py,
        # runtime/commands/fleet.py). A SIGTERM or SIGINT then stops the start-up at once,
        # with a line and not a KeyboardInterrupt traceback; the service's own handlers
        # replace these once it runs.
        stop = functools.partial(_stop_start_up, command)
        previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
        held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGHUP})
        try:
            return _main(argv)
        finally:  # a start-up that failed leaves no SIGHUP held (in-process callers, children)
            for s, handler in previous.items():
                signal.signal(s, handler)
            if signal.SIGHUP in signal.sigpending():  # a reopen for a service that never ran
                signal.sigtimedwait({signal.SIGHUP}, 0)
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
    return _main(argv)


def _stop_start_up(command: str, signum: int, frame: object) -> NoReturn:
    """End a start-up stopped by a signal at once: no estimate is written yet (a recording
    begun is crash-safe), and an exception raised here could land inside an extension
    module's import (numpy, gtsam) and come out as an ImportError."""
    code = 0 if signum == signal.SIGTERM else 128 + signum
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.write(
            f"relpose {command}: stopped by {signal.Signals(signum).name} while starting\n"
        )
        sys.stderr.flush()
    os._exit(code)


def _main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(argv)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(log_formatter(sys.stderr, os.environ))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, handlers=[handler])
    code = 0
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, not at exit, so that a closed pipe is caught below
    except BrokenPipeError:
        if _stdout_open():  # another pipe or socket broke: not the reader going away
            raise
        # stdout went away (`relpose eval ... | head`): the reader has what it wanted, so no
        # traceback; the command's own code (0 if it was cut short by the pipe, as `relpose
        # decode` does); later writes go to /dev/null
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return code


def _stdout_open() -> bool:
    """Whether stdout still has a reader (a pipe whose reader closed polls as an error)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return not any(events & (select.POLLERR | select.POLLHUP) for _, events in poll.poll(0))
    except (OSError, ValueError):  # no file descriptor: nothing says it broke
        return True


if __name__ == "__main__":
    sys.exit(main())
