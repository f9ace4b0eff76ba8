"""The fusion stages of an epoch in a second process, for replays on a machine with two cores.

:meth:`Pipeline.range_epoch` (the entry checks and Eq. 1) and :meth:`Pipeline.fuse_stages`
(the window, the particle filters, dead reckoning) share no state, so the caller's process can
decode, batch and solve Eq. 1 for epoch k + 1 while a forked child fuses epoch k. The child is a
copy of the caller's pipeline made before its first epoch; it fuses the
:class:`~runtime.estimator.pipeline.RangedEpoch` records in the order they were sent, which is
the order :meth:`Pipeline.process_stages` would have run them in: the estimates and counters are
those of the one-process pipeline, only later (an epoch's estimates come back after a batch of
epochs is fused), which suits a replay and not the live service.

Records go over a ``multiprocessing`` queue in batches, pickled by the sender itself (a queue's
feeder thread would print a pickling error and drop the message, and the other side would wait
for it forever); at most ``max_batches_in_flight`` batches are outstanding, so memory stays
bounded when the child is the slower side. A child that raises sends its traceback and stops;
one that dies is noticed when the caller next sends a batch or waits: both raise
:class:`FusionWorkerError` in the caller. The child ignores SIGINT: Ctrl-C interrupts the
caller, which then stops the child. Fork before starting threads (the session forks when it is
made).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import pickle
import queue
import signal
import traceback
from collections import Counter, deque
from collections.abc import Iterator, Mapping
from typing import Any

from runtime.estimator.estimates import PairEstimate, mark_degraded
from runtime.estimator.pipeline import Pipeline, RangedEpoch


class FusionWorkerError(RuntimeError):
    """The fusion process failed or died."""


def fork_available() -> bool:
    """Whether this platform can fork (the worker needs a copy of the caller's pipeline)."""
    return "fork" in multiprocessing.get_all_start_methods()


def _dumps(message: object) -> bytes:
    return pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with(parent_pid: int) -> None:
    """Have the kernel kill this child when its parent dies (SIGKILL, ``timeout``, the OOM
    killer): the child holds both ends of its inbox, so it would never see an EOF and would
    live on under PID 1. Linux only; elsewhere a no-op. The kernel sends it when the
    *thread* that forked ends: create the worker from the main thread (replay and the
    benchmarks do), not from a short-lived one."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return
    prctl(_PR_SET_PDEATHSIG, ctypes.c_ulong(signal.SIGKILL))
    if os.getppid() != parent_pid:  # the parent died before the request was in place
        os._exit(1)


def _serve(pipeline: Pipeline, inbox: Any, outbox: Any, parent_pid: int) -> None:
    """The child: fuse each batch of records in order, answer a sync with the diagnostics."""
    _die_with(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        while True:
            message = inbox.get()
            if message is None:  # stop: whatever the caller has not taken it does not want
                outbox.cancel_join_thread()  # (else exit waits for a reader to empty the pipe)
                return
            kind, payload = pickle.loads(message)
            if kind == "epochs":
                fused = [[b for b in pipeline.fuse_stages(r) if b] for r in payload]
                outbox.put(_dumps(("estimates", fused)))
            else:  # "sync": everything before it is fused
                outbox.put(_dumps(("diagnostics", pipeline.diagnostics())))
    except BaseException:  # whatever it is, the caller must hear of it
        outbox.put(_dumps(("error", traceback.format_exc())))


class FusionWorker:
    """Runs :meth:`Pipeline.fuse_stages` of ``pipeline`` (fresh: no epoch run yet) in a
    forked child; the caller keeps running :meth:`Pipeline.range_epoch` on its own copy."""

    def __init__(
        self,
        pipeline: Pipeline,
        *,
        batch_epochs: int = 32,
        max_batches_in_flight: int = 8,
        poll_s: float = 0.5,
    ) -> None:
        if pipeline.counters["epochs"] or pipeline.counters["epochs_time_not_advancing"]:
            raise ValueError("FusionWorker needs a pipeline that has not run an epoch yet")
        if batch_epochs < 1 or max_batches_in_flight < 1:
            raise ValueError("batch_epochs and max_batches_in_flight must be >= 1")
        ctx = multiprocessing.get_context("fork")
        self._inbox = ctx.Queue()
        self._outbox = ctx.Queue()
        self._batch_epochs = batch_epochs
        self._max_in_flight = max_batches_in_flight
        self._poll_s = poll_s
        self._pending: list[RangedEpoch] = []
        self._pending_ranging: list[tuple[list[PairEstimate], frozenset[str]]] = []
        # per batch sent: each epoch's ranging estimates and degraded robots, joined with the
        # child's stages
        self._sent: deque[list[tuple[list[PairEstimate], frozenset[str]]]] = deque()
        self._ready: deque[list[PairEstimate]] = deque()
        self._diagnostics: dict[str, int] | None = None
        self._closed = False
        self._process = ctx.Process(
            target=_serve, args=(pipeline, self._inbox, self._outbox, os.getpid()), daemon=True
        )
        self._process.start()

    def submit(
        self,
        ranging: list[PairEstimate],
        ranged: RangedEpoch,
        *,
        degraded: frozenset[str] = frozenset(),
    ) -> None:
        """Queue one epoch for fusion (sent with the next full batch); ``ranging``, its
        estimates of Eq. 1, come back first among the epoch's, and every estimate of the
        epoch is marked degraded for the robots in ``degraded``."""
        self._pending.append(ranged)
        self._pending_ranging.append((mark_degraded(ranging, degraded), degraded))
        if len(self._pending) >= self._batch_epochs:
            self._send_pending()

    def completed(self) -> Iterator[list[PairEstimate]]:
        """The stage batches of the epochs known to be fused, in epoch order (does not wait;
        the child is asked when a batch is sent)."""
        while self._ready:
            yield self._ready.popleft()

    def drain(self) -> Iterator[list[PairEstimate]]:
        """Send what is queued, wait until every epoch is fused, yield the rest; afterwards
        :meth:`diagnostics` holds the child's counters up to here."""
        self._send_pending()
        self._put(("sync", None))
        self._diagnostics = None
        while self._diagnostics is None:
            self._receive(block=True)
        while self._ready:
            yield self._ready.popleft()

    def diagnostics(self) -> dict[str, int]:
        """The fusion half's counters as of the last :meth:`drain` (empty before one)."""
        return dict(self._diagnostics or {})

    def _died(self) -> None:
        """The child is gone: what it sent before it went comes first (its traceback raises),
        then its death."""
        while self._receive(block=False):
            pass
        code = self._process.exitcode
        self.close()
        raise FusionWorkerError(f"the fusion process died (exit code {code})") from None

    def close(self) -> None:
        """Stop the child (epochs not drained are dropped)."""
        if self._closed:
            return
        self._closed = True
        if self._process.is_alive():
            self._inbox.put(None)
            self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        for q in (self._inbox, self._outbox):
            q.close()
            q.cancel_join_thread()

    def _put(self, message: tuple) -> None:
        if self._closed:
            raise FusionWorkerError("the fusion worker is closed")
        self._inbox.put(_dumps(message))

    def _send_pending(self) -> None:
        if not self._pending:
            return
        self._put(("epochs", self._pending))
        self._sent.append(self._pending_ranging)
        self._pending, self._pending_ranging = [], []
        while len(self._sent) > self._max_in_flight:
            self._receive(block=True)
        while self._sent and self._receive(block=False):
            pass
        if not self._process.is_alive():
            self._died()

    def _receive(self, *, block: bool) -> bool:
        """Take one message from the child; False when none was there (``block=False``)."""
        while True:
            try:
                timeout = self._poll_s if block else None
                kind, payload = pickle.loads(self._outbox.get(block=block, timeout=timeout))
                break
            except queue.Empty:
                if not block:
                    return False
                if not self._process.is_alive():
                    self._died()
        if kind == "error":
            self.close()
            raise FusionWorkerError(f"the fusion process failed:\n{payload}")
        if kind == "diagnostics":
            self._diagnostics = payload
            return True
        for (ranging, degraded), stages in zip(self._sent.popleft(), payload, strict=True):
            self._ready.append(ranging)
            self._ready.extend(mark_degraded(batch, degraded) for batch in stages)
        return True


def merged_counters(*parts: Mapping[str, int]) -> dict[str, int]:
    """Counters of the two halves of one pipeline added up."""
    total: Counter[str] = Counter()
    for part in parts:
        total.update(part)
    return dict(total)
