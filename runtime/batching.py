"""Records to epochs: time alignment of ranges and odometry.

The batcher is pure: time advances only with the timestamps it is given (``host_time_ns`` of
the records, or an explicit :meth:`EpochBatcher.advance_to` from the service's clock), so live
runs, replays and simulations batch identically.

Epoch k ends at ``t_k = t_0 + k * period``; it holds every range whose ``host_time_ns`` lies in
``(t_k - period, t_k]`` and, per robot, the odometry increment from ``t_(k-1)`` to ``t_k``: the
epoch's state is at ``t_k``, so a range and an odometry sample stamped at the same instant
meet in the same epoch (MURP's 1 Hz windows are all stamped on whole seconds; with ranges in
``[t_k - period, t_k)`` their odometry would be a whole period ahead of them).
Odometry samples of one read share its stamp: each after the first is taken 1 ns after the one
before, so none is lost (a reset it carries neither). Odometry poses are interpolated linearly
(θ on the circle) between samples; where no sample at
or after ``t_k`` exists yet the increment stops at the newest sample and the rest is carried
into the next epoch, so increments always add up to the odometry's own motion; a source
silent for longer than its timeout gives no increment at all (``odometry_stale``, below
:meth:`EpochBatcher._increment`) and restarts the chain when it resumes (a source slower than
the timeout, down to 0.5 Hz, is not silent between its samples once two equal gaps told its
rate). An epoch is
emitted once data more than ``latency_ns`` past its end has been seen (or time advanced past it), or
earlier, as soon as every active ranging node (one heard within the last ``active_epochs``
periods) is done with it: it has reported after the epoch's end, or in the epoch with its
next frame, one frame interval (the median of its last five) later, due after the end (a
node's frames arrive in time order). LinkTrack nodes send one frame per update, so a complete
epoch need not wait for the latency bound, and an epoch longer than a node's frame interval
waits for all of that node's frames. The first epoch always waits (the active set is not
known yet). A range stamped in an epoch that was closed early (a frame sooner than its
interval said, or two frames read at once) was not late: it goes into the next epoch
(``ranges_deferred``). Any other record older than the last emitted epoch is counted as late
and dropped.

Time jumps: a record (range frame or odometry sample) more than ``max_jump_ns`` after the
newest time seen is held, not used: a lone one is a glitch of its clock and is dropped
(``records_far_ahead``) when the next record comes at the old time. A record read later than
it and within ``max_jump_ns`` of it confirms the jump (the clock did jump, or every device
was silent that long: ``time_jumps``): the held records go in first, nothing is lost, and
time goes on from there. Records of the same read share its stamp, so they do not confirm
each other. A stretch longer than ``max_jump_ns`` without any record is skipped instead of
being emitted as empty epochs one by one (``epochs_skipped``): a replay across a gap of
hours stays cheap. It is a silence of every odometry source as well: no increment spans it.

Ranges are held as blocks (one per frame: one measuring node, one time, arrays of peers and
ranges) and grouped by robot pair with array operations once per epoch.
"""

from __future__ import annotations

import bisect
import itertools
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from operator import itemgetter

import numpy as np

from drivers.records import OdometrySample, RangeSample
from runtime.geometry import between, wrap_angle


@dataclass(frozen=True, slots=True)
class RangeBatch:
    """The ranges between the nodes of two robots ``a < b`` in one epoch.

    ``node_a[m]`` is on robot a and ``node_b[m]`` on robot b whichever node measured;
    ``measured_by_a[m]`` says which direction the range was measured in.
    """

    node_a: np.ndarray
    node_b: np.ndarray
    range_m: np.ndarray
    measured_by_a: np.ndarray
    host_time_ns: np.ndarray


@dataclass(frozen=True, slots=True)
class OdometryIncrement:
    """Motion of one robot between two epoch times, in the body frame at the earlier one."""

    delta: np.ndarray  # (dx_m, dy_m, dtheta_rad)
    covariance: np.ndarray | None  # 3x3, None when the source gave none
    discontinuity: bool
    duration_s: float

    def __reduce__(self) -> tuple:  # by constructor arguments: see PairEstimate.__reduce__
        return (
            OdometryIncrement,
            (self.delta, self.covariance, self.discontinuity, self.duration_s),
        )


@dataclass(frozen=True, slots=True)
class Epoch:
    """Everything measured in one epoch, ready for the estimator."""

    index: int
    t_ns: int
    ranges: Mapping[tuple[str, str], RangeBatch]
    odometry: Mapping[str, OdometryIncrement | None]

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9


@dataclass
class _OdometryTrack:
    times_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    covariances: list[np.ndarray | None] = field(default_factory=list)
    breaks: list[bool] = field(default_factory=list)  # break *before* sample i
    consumed_ns: int | None = None  # odometry time up to which increments were emitted
    read_ns: int | None = None  # the stamp of the newest sample as given (before spacing)
    interval_ns: int = 0  # between its two newest samples, if that was no silence
    gap_ns: int = 0  # between its two newest samples, whatever it was
    stale: bool = False  # silent past the timeout: no increments until it resumes
    silence_of: int | None = None  # the sample the last counted silence followed
    pending_break: bool = False  # a dropped sample carried a discontinuity: the next kept one


_TIME = itemgetter(0)
_Block = tuple[int, int, int, np.ndarray, np.ndarray]


# an odometry gap within 20 % of the one before is the source's rate, up to 2 s (0.5 Hz):
# longer steady gaps are a device coming and going
STEADY_GAP_TOLERANCE = 0.2
MAX_STEADY_GAP_NS = 2_000_000_000
_INTERVALS = 5  # frame intervals of a node whose median says when its next frame is due


class EpochBatcher:
    """Group time-stamped records into fixed-period epochs (see module docstring)."""

    def __init__(
        self,
        node_robot: Mapping[int, str],
        odometry_robots: Iterable[str] = (),
        *,
        period_ns: int = 20_000_000,
        latency_ns: int = 40_000_000,
        start_ns: int | None = None,
        early_close: bool = True,
        active_epochs: int = 5,
        max_jump_ns: int = 10_000_000_000,
        odometry_timeout_ns: int = 500_000_000,
    ) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be positive")
        self.odometry_timeout_ns = int(odometry_timeout_ns)
        self.max_jump_ns = int(max_jump_ns)
        # records far ahead of the newest time (all of one read, stamped _held_ns), held until
        # a later one confirms the jump: the calls that add them
        self._held: list[Callable[[], list[Epoch]]] = []
        self._held_ns = 0
        self.node_robot = dict(node_robot)
        self._robot_names = sorted(set(self.node_robot.values()))
        rank = {robot: k for k, robot in enumerate(self._robot_names)}
        # a node's robot as its index in the sorted names: a < b as names iff as ranks
        self._rank_of = {node: rank[robot] for node, robot in self.node_robot.items()}
        ids = sorted(self.node_robot)
        self._node_ids = np.array(ids, dtype=np.int64)  # sorted, for np.searchsorted
        self._node_rank = np.array([self._rank_of[i] for i in ids], dtype=np.int64)
        self.period_ns = int(period_ns)
        self.latency_ns = int(latency_ns)
        self._next_end_ns: int | None = None if start_ns is None else start_ns + self.period_ns
        self._index = 0
        # (host_time_ns, local node, its robot's rank, peer node ids, range_m): one frame
        self._ranges: list[_Block] = []
        self._odometry = {robot: _OdometryTrack() for robot in odometry_robots}
        self._newest_ns: int | None = None
        self.early_close = early_close
        self.active_epochs = int(active_epochs)
        self._node_last_ns: dict[int, int] = {}  # node -> newest range time received
        self._node_intervals_ns: dict[int, list[int]] = {}  # node -> its last frame intervals
        self._node_interval_ns: dict[int, int] = {}  # node -> their median
        self._early_end_ns: int | None = None  # end of the last epoch if it closed early
        self._open_nodes: set[int] = set()  # nodes with a range in the open epoch
        self.counters: Counter[str] = Counter()

    # -- input ---------------------------------------------------------------------------
    def add_range(self, sample: RangeSample) -> list[Epoch]:
        """Add one range; return the epochs this completes."""
        return self.add_ranges((sample,))

    def add_ranges(self, samples: Sequence[RangeSample]) -> list[Epoch]:
        """Add the ranges of one frame (or any batch); return the epochs they complete."""
        if not samples:
            return []
        samples = list(samples)
        newest = max(s.host_time_ns for s in samples)
        return self._admit(newest, lambda: self._add_ranges(samples, newest))

    def _add_ranges(self, samples: Sequence[RangeSample], newest: int) -> list[Epoch]:
        self._start_clock(min(s.host_time_ns for s in samples))
        accepted = 0
        start = 0
        for k in range(1, len(samples) + 1):
            first = samples[start]
            if k < len(samples):
                s = samples[k]
                if s.host_time_ns == first.host_time_ns and s.local_node_id == first.local_node_id:
                    continue  # same frame: one block
            run = samples[start:k]
            accepted += self._accept(
                first.host_time_ns,
                first.local_node_id,
                np.array([s.peer_node_id for s in run], dtype=np.int64),
                np.array([s.range_m for s in run], dtype=float),
            )
            start = k
        self.counters["ranges"] += accepted
        return self._see(newest)

    def add_range_block(
        self, local_node_id: int, peer_node_id: np.ndarray, range_m: np.ndarray, host_time_ns: int
    ) -> list[Epoch]:
        """Add the ranges one node measured at one time (one frame, e.g. a
        :class:`drivers.linktrack.RangeBlock`); return the epochs they complete.

        The same as :meth:`add_ranges` of the equivalent samples; the arrays (integer ids,
        float ranges in metres) are kept, not copied, and must not change afterwards.
        """
        if not len(peer_node_id):
            return []

        def add() -> list[Epoch]:
            self._start_clock(host_time_ns)
            accepted = self._accept(host_time_ns, local_node_id, peer_node_id, range_m)
            self.counters["ranges"] += accepted
            return self._see(host_time_ns)

        return self._admit(host_time_ns, add)

    def add_odometry(self, robot: str, sample: OdometrySample) -> list[Epoch]:
        """Add one odometry sample of ``robot``; return the epochs this completes."""
        t = sample.host_time_ns
        return self._admit(t, lambda: self._add_odometry(robot, sample, t))

    def _add_odometry(self, robot: str, sample: OdometrySample, t: int) -> list[Epoch]:
        track = self._odometry.get(robot)
        if track is None:
            self.counters["odometry_unknown_robot"] += 1
            return self._see(t)
        stamp = t
        dropped = None
        if track.times_ns and t == track.read_ns:  # one read, several samples: kept in order
            t = track.times_ns[-1] + 1
        elif track.times_ns and t <= track.times_ns[-1]:
            dropped = "odometry_out_of_order"
        if dropped is None and track.consumed_ns is not None and t <= track.consumed_ns:
            dropped = "late_odometry"
        pose = np.array([sample.x_m, sample.y_m, sample.theta_rad], dtype=float)
        if dropped is None and not np.all(np.isfinite(pose)):
            dropped = "odometry_invalid"
        if dropped is not None:
            self.counters[dropped] += 1
            # a reset it announced still breaks the chain, at the next sample kept
            track.pending_break = track.pending_break or bool(sample.discontinuity)
            return self._see(t)
        cov = None if sample.covariance is None else np.asarray(sample.covariance).reshape(3, 3)
        after_silence = False
        if track.times_ns:
            gap = t - track.times_ns[-1]
            # a gap longer than the silence limit is a silence, whether the epochs inside it
            # were closed before this sample came (live) or after (a replay); it is not the
            # source's sample interval (which would lift the limit to 5 gaps), unless the
            # gap before was the same: a source slower than the timeout (1 Hz against 0.5 s)
            # learns its interval from its second steady gap, instead of every sample
            # starting a new chain and all its motion being lost (not past 2 s: one sample
            # every 8 s is a device in a reconnect loop, whose 40 s limit would have the
            # robot stand still in between)
            steady = (
                gap <= MAX_STEADY_GAP_NS
                and abs(gap - track.gap_ns) <= STEADY_GAP_TOLERANCE * track.gap_ns
            )
            track.gap_ns = gap
            after_silence = gap > self._silent_after(track) and not steady
            if not after_silence:
                track.interval_ns = gap
            elif track.silence_of != track.times_ns[-1]:  # not counted yet (epoch by epoch)
                track.silence_of = track.times_ns[-1]
                self.counters["odometry_stale"] += 1
        track.times_ns.append(t)
        track.poses.append(pose)
        track.covariances.append(cov)
        # back from silence: where the motion of the gap fell among the epochs is unknown
        track.breaks.append(
            bool(sample.discontinuity) or track.stale or after_silence or track.pending_break
        )
        track.stale = track.pending_break = False
        track.read_ns = stamp
        self.counters["odometry"] += 1
        return self._see(t)

    def advance_to(self, now_ns: int) -> list[Epoch]:
        """Advance time without data (the live service calls this on its clock)."""
        return self._see(now_ns)

    def flush(self) -> list[Epoch]:
        """Emit every epoch that has data, e.g. at the end of a replay (records still held
        as far ahead are dropped: nothing confirmed them)."""
        self._drop_held()
        if self._newest_ns is None:
            return []
        return self._see(self._newest_ns + self.latency_ns + self.period_ns)

    # -- internals -----------------------------------------------------------------------
    def _accept(self, t: int, node: int, peers: np.ndarray, ranges_m: np.ndarray) -> int:
        """Hold one block unless it is late; return the number of ranges accepted."""
        end = self._next_end_ns
        assert end is not None
        deferred = False
        if t <= end - self.period_ns:
            if self._early_end_ns is None or t <= self._early_end_ns - self.period_ns:
                self.counters["late_ranges"] += len(peers)
                return 0
            self.counters["ranges_deferred"] += len(peers)  # into the open epoch
            deferred = True
        self._ranges.append((t, node, self._rank_of.get(node, -1), peers, ranges_m))
        if t <= end and not deferred:
            self._open_nodes.add(node)
        last = self._node_last_ns.get(node, -1)
        if t > last:
            if last >= 0:  # the median of the last few: two frames read at once mislead none
                recent = self._node_intervals_ns.setdefault(node, [])
                recent.append(t - last)
                del recent[:-_INTERVALS]
                self._node_interval_ns[node] = sorted(recent)[len(recent) // 2]
            self._node_last_ns[node] = t
        return len(peers)

    def _admit(self, t_ns: int, add: Callable[[], list[Epoch]]) -> list[Epoch]:
        """Add a record stamped ``t_ns`` (``add()``), or hold it while it is far ahead of the
        newest time (module docstring: time jumps); return the epochs completed."""
        newest = self._newest_ns
        if newest is None or t_ns - newest <= self.max_jump_ns:
            self._drop_held()  # a record at the old time: what was held was a glitch
            return add()
        if self._held and self._held_ns < t_ns <= self._held_ns + self.max_jump_ns:
            self.counters["time_jumps"] += 1  # a later read confirms: the held go in first
            release, self._held = self._held, []
            return [e for held_add in release for e in held_add()] + add()
        if not (self._held and t_ns == self._held_ns):  # not the held ones' read: a glitch
            self._drop_held()
            self._held_ns = t_ns
        self._held.append(add)
        return []

    def _drop_held(self) -> None:
        if self._held:
            self.counters["records_far_ahead"] += len(self._held)
            self._held = []

    def _first_data_ns(self) -> int:
        """Time of the oldest record not yet in an epoch (the newest time when none is)."""
        first = min((block[0] for block in self._ranges), default=self._newest_ns)
        assert first is not None
        for track in self._odometry.values():
            times = track.times_ns
            i = 0 if track.consumed_ns is None else bisect.bisect_right(times, track.consumed_ns)
            if i < len(times):
                first = min(first, times[i])
        return first

    def _start_clock(self, t_ns: int) -> None:
        if self._next_end_ns is None:
            self._next_end_ns = t_ns + (-t_ns) % self.period_ns  # the first end at or after t

    def _see(self, t_ns: int) -> list[Epoch]:
        if self._newest_ns is None or t_ns > self._newest_ns:
            self._newest_ns = t_ns
        self._start_clock(t_ns)
        assert self._next_end_ns is not None
        epochs: list[Epoch] = []
        while True:
            timed_out = self._newest_ns > self._next_end_ns + self.latency_ns
            if not (timed_out or self._complete()):
                break
            first = self._first_data_ns() if timed_out else self._next_end_ns
            if first - self._next_end_ns > self.max_jump_ns:
                skip = -((self._next_end_ns - first) // self.period_ns)
                self._next_end_ns += skip * self.period_ns  # the next epoch holds that record
                self.counters["epochs_skipped"] += skip
                self._early_end_ns = None  # nothing before the gap is on time any more
                self._break_tracks_at(first)
                continue
            self._early_end_ns = None if timed_out else self._next_end_ns
            epochs.append(self._emit(self._next_end_ns))
            self._next_end_ns += self.period_ns
            end = self._next_end_ns
            self._open_nodes = {block[1] for block in self._ranges if block[0] <= end}
        return epochs

    def _break_tracks_at(self, first_ns: int) -> None:
        """A skipped stretch (no record for over ``max_jump_ns``) is a silence of every
        odometry source: as after a silence seen epoch by epoch (:meth:`_increment`), the
        chain restarts at the first sample after it (a break), or at the next sample to come,
        instead of one increment bridging the gap."""
        for track in self._odometry.values():
            times = track.times_ns
            i = bisect.bisect_left(times, first_ns)
            if not times or (i < len(times) and (i == 0 or track.breaks[i])):
                continue  # nothing before the gap, or already a break
            if not track.stale and track.silence_of != times[i - 1]:  # once per silence
                track.silence_of = times[i - 1]
                self.counters["odometry_stale"] += 1
            if i < len(times):
                track.breaks[i] = True
            else:
                track.stale = True

    def _complete(self) -> bool:
        """Every active node has reported in the open epoch (see the module docstring)."""
        if not self.early_close or not self._open_nodes or self._index == 0:
            return False
        assert self._newest_ns is not None
        oldest = self._newest_ns - self.active_epochs * self.period_ns
        end = self._next_end_ns
        assert end is not None
        # A node's frames arrive in time order: one already heard after the epoch's end (its
        # frame for this epoch fell into the next one) has nothing more to add to it; one
        # heard in it is done unless its next frame is due before the end.
        open_nodes = self._open_nodes
        interval = self._node_interval_ns
        active = False
        for n, t in self._node_last_ns.items():
            if t >= oldest:
                if t <= end and (n not in open_nodes or t + interval.get(n, 0) <= end):
                    return False
                active = True
        return active

    def _emit(self, end_ns: int) -> Epoch:
        self._ranges.sort(key=_TIME)  # stable: a block keeps its place among equal times
        split = bisect.bisect_right(self._ranges, end_ns, key=_TIME)
        batch, self._ranges = self._ranges[:split], self._ranges[split:]
        epoch = Epoch(
            index=self._index,
            t_ns=end_ns,
            ranges=self._group_ranges(batch),
            odometry={
                robot: self._increment(track, end_ns) for robot, track in self._odometry.items()
            },
        )
        self._index += 1
        self.counters["epochs"] += 1
        return epoch

    def _robot_ranks(self, node_ids: np.ndarray) -> np.ndarray:
        """Index of each node's robot in the sorted robot names; -1 for an unknown node."""
        known = self._node_ids
        if not known.size:
            return np.full(node_ids.shape, -1, dtype=np.int64)
        i = np.searchsorted(known, node_ids)
        np.minimum(i, known.size - 1, out=i)
        return np.where(known[i] == node_ids, self._node_rank[i], -1)

    def _group_ranges(self, batch: list[_Block]) -> dict[tuple[str, str], RangeBatch]:
        """The ranges of one epoch per robot pair ``a < b``, robot a's node first; the rows of
        a pair keep their order in ``batch`` (time order)."""
        if not batch:
            return {}
        counts = [len(block[3]) for block in batch]
        local = np.repeat(np.array([block[1] for block in batch], dtype=np.int64), counts)
        rank_l = np.repeat(np.array([block[2] for block in batch], dtype=np.int64), counts)
        t_ns = np.repeat(np.array([block[0] for block in batch], dtype=np.int64), counts)
        peer = np.concatenate([block[3] for block in batch], dtype=np.int64)
        rank_p = self._robot_ranks(peer)
        known = (rank_l >= 0) & (rank_p >= 0)
        same = rank_l == rank_p
        self._count_dropped(~known, known & same)
        rows = np.flatnonzero(known & ~same)
        if not rows.size:
            return {}
        rl, rp = rank_l[rows], rank_p[rows]
        by_a = rl < rp
        code = np.minimum(rl, rp) * len(self._robot_names) + np.maximum(rl, rp)
        order = np.argsort(code, kind="stable")  # by pair, each pair's rows in batch order
        rows, code, by_a = rows[order], code[order], by_a[order]
        la, pe = local[rows], peer[rows]
        node_a, node_b = np.where(by_a, la, pe), np.where(by_a, pe, la)
        range_m = np.concatenate([block[4] for block in batch], dtype=float)[rows]
        t_ns = t_ns[rows]
        bounds = [0, *(np.flatnonzero(code[1:] != code[:-1]) + 1).tolist(), rows.size]
        out = {}
        for lo, hi in itertools.pairwise(bounds):
            a, b = divmod(int(code[lo]), len(self._robot_names))
            out[(self._robot_names[a], self._robot_names[b])] = RangeBatch(
                node_a=node_a[lo:hi],
                node_b=node_b[lo:hi],
                range_m=range_m[lo:hi],
                measured_by_a=by_a[lo:hi],
                host_time_ns=t_ns[lo:hi],
            )
        return out

    def _count_dropped(self, unknown: np.ndarray, intra: np.ndarray) -> None:
        """Count ranges with an unknown node and intra-robot ones, in order of first sight."""
        counts = [
            (int(np.argmax(mask)), name, n)
            for mask, name in ((unknown, "ranges_unknown_node"), (intra, "ranges_intra_robot"))
            if (n := int(np.count_nonzero(mask)))
        ]
        for _, name, n in sorted(counts):
            self.counters[name] += n

    def _increment(self, track: _OdometryTrack, end_ns: int) -> OdometryIncrement | None:
        """Odometry motion from the previous epoch to ``end_ns`` (None without data).

        No increment spans a discontinuity: the chain restarts at the newest break sample in
        the interval and the increment is flagged. A track whose newest sample is more than
        ``odometry_timeout_ns`` (at least 3 periods and 5 of its own sample intervals) before
        ``end_ns`` is silent: None (counted once per silence, ``odometry_stale``), not a
        zero-length increment that would say the robot stands still, and its next sample
        starts a new chain.
        """
        if not track.times_ns:
            return None
        times = track.times_ns
        # the newest sample up to end_ns (in a replay a sample after a silence may be in
        # already while the epochs inside the silence are closed)
        newest = times[max(bisect.bisect_right(times, end_ns) - 1, 0)]
        if end_ns - newest > self._silent_after(track):  # a dead source is no proof of
            # standing still
            if track.silence_of != newest:  # once per silence
                track.silence_of = newest
                self.counters["odometry_stale"] += 1
            if newest == times[-1]:  # the next sample starts a new chain (one that came
                track.stale = True  # already is a break: _add_odometry saw the gap)
            return None
        if track.consumed_ns is None:
            track.consumed_ns = times[0]  # the first increment starts at the first sample
        start = track.consumed_ns
        stop = min(end_ns, times[-1])
        i1 = bisect.bisect_right(times, stop)
        if i1 < len(times) and times[i1 - 1] != stop and track.breaks[i1]:
            stop = times[i1 - 1]  # never interpolate towards a sample after a break
        if stop <= start:
            return OdometryIncrement(np.zeros(3), None, False, 0.0)
        i0 = bisect.bisect_right(times, start)
        breaks = [i for i in range(i0, i1) if track.breaks[i]]
        if breaks:
            start = times[breaks[-1]]
        delta = between(self._pose_at(track, start), self._pose_at(track, stop))
        cov = self._covariance(track, start, stop, i0, i1)
        track.consumed_ns = stop
        self._trim(track)
        return OdometryIncrement(delta, cov, bool(breaks), (stop - start) * 1e-9)

    def _silent_after(self, track: _OdometryTrack) -> int:
        """How long without a sample a track is silent: ``odometry_timeout_ns``, at least 3
        epoch periods and 5 of its sample intervals."""
        return max(self.odometry_timeout_ns, 3 * self.period_ns, 5 * track.interval_ns)

    @staticmethod
    def _pose_at(track: _OdometryTrack, t_ns: int) -> np.ndarray:
        i = bisect.bisect_left(track.times_ns, t_ns)
        if i < len(track.times_ns) and track.times_ns[i] == t_ns:
            return track.poses[i]
        p0, p1 = track.poses[i - 1], track.poses[i]
        t0, t1 = track.times_ns[i - 1], track.times_ns[i]
        a = (t_ns - t0) / (t1 - t0)
        theta = p0[2] + a * float(wrap_angle(p1[2] - p0[2]))
        return np.array([*(p0[:2] + a * (p1[:2] - p0[:2])), theta])

    @staticmethod
    def _covariance(
        track: _OdometryTrack, start: int, stop: int, i0: int, i1: int
    ) -> np.ndarray | None:
        """Sum of the sample covariances overlapping (start, stop], pro rata by time."""
        total = np.zeros((3, 3))
        seen = False
        for i in range(max(i0, 1), min(i1 + 1, len(track.times_ns))):
            cov = track.covariances[i]
            if cov is None:
                continue
            t0, t1 = track.times_ns[i - 1], track.times_ns[i]
            overlap = min(t1, stop) - max(t0, start)
            if overlap > 0:
                total += cov * (overlap / (t1 - t0))
                seen = True
        return total if seen else None

    @staticmethod
    def _trim(track: _OdometryTrack) -> None:
        """Drop samples no longer needed for interpolation (memory stays flat)."""
        assert track.consumed_ns is not None
        keep = max(bisect.bisect_right(track.times_ns, track.consumed_ns) - 1, 0)
        if keep:
            del track.times_ns[:keep], track.poses[:keep]
            del track.covariances[:keep], track.breaks[:keep]
