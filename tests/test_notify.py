import os
import socket

from runtime.notify import RETRY_S, Heartbeat, Notifier


def test_notifier_sends_datagrams(tmp_path):
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rx.settimeout(2)
    n = Notifier(
        {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}
    )
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert n.ready("uwb 3/3")
    assert rx.recv(4096) == b"READY=1\nSTATUS=uwb 3/3"
    assert n.watchdog()
    assert rx.recv(4096) == b"WATCHDOG=1"
    n.close()
    rx.close()


def test_abstract_socket_and_disabled():
    name = f"relpose-test-{os.getpid()}"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind("\0" + name)
    rx.settimeout(2)
    n = Notifier({"NOTIFY_SOCKET": "@" + name})
    assert n.status("ok") and rx.recv(100) == b"STATUS=ok"
    rx.close()
    off = Notifier({})
    assert not off.enabled and not off.ready("x") and off.watchdog_interval_s is None
    # A watchdog meant for another process is not ours.
    assert (
        Notifier(
            {"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}
        ).watchdog_interval_s
        is None
    )


def test_a_supervisor_that_does_not_read_never_blocks_the_sender(tmp_path):
    """A full datagram queue (nobody reading) drops the notification instead of blocking the
    service's main loop in sendto (it hung the service's SIGTERM in a test)."""
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path})
    sent = [n.watchdog() for _ in range(1000)]  # far past the queue's length
    assert sent[0] and not all(sent)
    n.close()
    rx.close()


def _fill(n: Notifier) -> None:
    """Send until the unread socket's queue refuses one more datagram."""
    while n.status("fill"):
        pass


def _drain(rx: socket.socket) -> list[bytes]:
    out = []
    rx.setblocking(False)
    try:
        while True:
            out.append(rx.recv(4096))
    except BlockingIOError:
        return out


def test_heartbeat_sends_ready_once_and_retries_a_refused_one_later(tmp_path):
    """A READY=1 the full queue refused goes out again RETRY_S later, not on every call."""
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path})
    beat = Heartbeat(n)
    _fill(n)
    t0 = 10**12
    assert not beat.ready(t0, "up") and not beat.ready_sent
    _drain(rx)
    assert not beat.ready(t0 + int(RETRY_S * 1e9) - 1, "up")  # not yet due again
    assert _drain(rx) == []
    assert beat.ready(t0 + int(RETRY_S * 1e9), "up") and beat.ready_sent
    assert beat.ready(t0 + int(RETRY_S * 1e9) + 1, "up")  # once only
    assert _drain(rx) == [b"READY=1\nSTATUS=up"]
    n.close()
    rx.close()


def test_heartbeat_pings_each_interval_while_healthy_and_retries_a_refused_ping(tmp_path):
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})  # ping every 1 s
    beat = Heartbeat(n)
    t0 = 10**12
    beat.watchdog(t0, lambda _: True)
    beat.watchdog(t0 + 999_999_999, lambda _: True)  # within the interval
    assert _drain(rx) == [b"WATCHDOG=1"]
    beat.watchdog(t0 + 10**9, lambda _: False)  # due but unhealthy: nothing
    assert _drain(rx) == []
    _fill(n)
    beat.watchdog(t0 + 10**9, lambda _: True)  # refused
    _drain(rx)
    beat.watchdog(t0 + 10**9 + int(RETRY_S * 1e9) - 1, lambda _: True)
    assert _drain(rx) == []
    beat.watchdog(t0 + 10**9 + int(RETRY_S * 1e9), lambda _: True)
    assert _drain(rx) == [b"WATCHDOG=1"]
    n.close()
    rx.close()


def test_heartbeat_outside_systemd_counts_ready_as_sent():
    beat = Heartbeat(Notifier({}))
    assert beat.ready(0, "up")
    beat.watchdog(0, lambda _: 1 / 0)  # no watchdog: health is not even asked


def test_logs_to_the_journal_carry_the_priority_and_no_time(tmp_path):
    import logging
    import os

    from runtime.cli import JournalFormatter, log_formatter

    with open(tmp_path / "stderr", "w") as stream:
        st = os.fstat(stream.fileno())
        journal = log_formatter(stream, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        other = log_formatter(stream, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
    assert isinstance(journal, JournalFormatter) and not isinstance(other, JournalFormatter)

    def line(formatter, level):
        record = logging.LogRecord("relpose.service", level, __file__, 1, "uwb2 lost", None, None)
        return formatter.format(record)

    assert line(journal, logging.WARNING) == "<4>relpose.service: uwb2 lost"
    assert line(journal, logging.INFO) == "<6>relpose.service: uwb2 lost"
    assert line(journal, logging.ERROR).startswith("<3>")
    assert line(other, logging.WARNING).endswith(" WARNING relpose.service: uwb2 lost")
