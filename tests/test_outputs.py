import csv
import itertools
import json
import math
import socket
from dataclasses import replace

import numpy as np
import pytest

from runtime.estimator.estimates import PairEstimate
from runtime.outputs import CSV_COLUMNS, CsvOutput, JsonLinesOutput, TumOutput, UdpOutput


def est(t_s, theta=0.5, stage="pf"):
    cov = tuple(np.diag([0.01, 0.02, 0.003]).ravel())
    return PairEstimate(int(t_s * 1e9), "1", "2", stage, 1.5, -0.25, theta, cov, ("X",))


def test_jsonl_and_reopen_after_rotation(tmp_path):
    path = tmp_path / "est.jsonl"
    out = JsonLinesOutput(path)
    out.write([est(1.0)])
    path.rename(tmp_path / "est.jsonl.1")  # logrotate moves the file, then SIGHUP
    out.reopen()
    out.write([est(2.0), est(2.0, stage="window")])
    out.close()
    old = [json.loads(x) for x in (tmp_path / "est.jsonl.1").read_text().splitlines()]
    new = [json.loads(x) for x in path.read_text().splitlines()]
    assert [o["t_s"] for o in old] == [1.0]
    assert [(o["t_s"], o["stage"]) for o in new] == [(2.0, "pf"), (2.0, "window")]
    assert new[0]["covariance"][4] == 0.02 and new[0]["quality"] == ["X"]


def test_csv_columns(tmp_path):
    out = CsvOutput(tmp_path / "e.csv")
    out.write([est(0.5), replace(est(0.52), degraded=True)])
    out.close()
    with open(tmp_path / "e.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert float(rows[0]["x"]) == 1.5 and float(rows[0]["cov_yy"]) == 0.02
    assert rows[0]["stage"] == "pf"
    assert [r["degraded"] for r in rows] == ["0", "1"]


def test_csv_appended_to_a_file_with_other_columns_starts_a_new_one(tmp_path):
    old_header = ",".join(CSV_COLUMNS[:-1])  # before the degraded column
    (tmp_path / "e.csv").write_text(old_header + "\n0.5,a,b,1,2,3\n")
    out = CsvOutput(tmp_path / "e.csv")
    out.write([est(1.0)])
    out.close()
    with open(tmp_path / "e.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS and rows[0]["degraded"] == "0" and len(rows) == 1
    assert (tmp_path / "e.csv.1").read_text().startswith(old_header + "\n0.5")
    out = CsvOutput(tmp_path / "e.csv")  # its own header: appended to
    out.write([est(2.0)])
    out.close()
    assert len((tmp_path / "e.csv").read_text().splitlines()) == 3


def test_file_outputs_reach_the_file_at_each_write(tmp_path):
    """What a killed service (kill -9, a watchdog abort) or a reader following the file sees:
    every row written so far, in every file output."""
    outs = [CsvOutput(tmp_path / "e.csv"), JsonLinesOutput(tmp_path / "e.jsonl")]
    for out in outs:
        out.write([est(0.5), est(0.52)])
    assert len((tmp_path / "e.csv").read_text().splitlines()) == 3  # header and two rows
    assert len((tmp_path / "e.jsonl").read_text().splitlines()) == 2
    for out in outs:
        out.close()


def test_tum_quaternion_encodes_heading(tmp_path):
    out = TumOutput(tmp_path)
    out.write([est(3.0, theta=-2.0)])
    out.close()
    header, row = (tmp_path / "T_1_2.pf.tum").read_text().splitlines()
    assert header.startswith("# boot_id ")
    fields = row.split()
    assert len(fields) == 8
    qz, qw = float(fields[6]), float(fields[7])
    assert math.isclose(2 * math.atan2(qz, qw), -2.0, abs_tol=1e-8)


def tum_times(path):
    """The timestamps of a TUM file, checked as evo reads it: '#' lines skipped, 8 finite
    numbers a row, timestamps strictly increasing."""
    lines = path.read_text().splitlines()
    rows = [list(map(float, line.split())) for line in lines if not line.startswith("#")]
    assert all(len(r) == 8 and all(map(math.isfinite, r)) for r in rows)
    times = [r[0] for r in rows]
    assert all(b > a for a, b in itertools.pairwise(times)), times
    return times


def test_tum_rows_stay_strictly_increasing_and_finite(tmp_path):
    out = TumOutput(tmp_path)
    rows = [est(1.0), est(2.0), est(1.5), est(2.0), est(2.0000004), est(3.0)]
    rows.append(replace(est(4.0), x_m=math.nan))
    out.write(rows)
    out.close()
    assert tum_times(tmp_path / "T_1_2.pf.tum") == [1.0, 2.0, 3.0]
    assert out.skipped == len(rows) - 3


def test_tum_a_new_run_on_a_restarted_clock_gets_its_own_file(tmp_path):
    # relpose run stamps with the host's monotonic clock, which starts again at each boot
    for times in ([100.0, 101.0], [5.0, 6.0], [7.0], [1.0]):
        out = TumOutput(tmp_path)
        out.write([est(t) for t in times])
        out.close()
    assert tum_times(tmp_path / "T_1_2.pf.tum") == [100.0, 101.0]
    assert tum_times(tmp_path / "T_1_2.pf.1.tum") == [5.0, 6.0, 7.0]  # 7 s continues it
    assert tum_times(tmp_path / "T_1_2.pf.2.tum") == [1.0]


def test_tum_a_restart_goes_after_the_newest_file_and_drops_a_cut_row(tmp_path):
    # boot 1 wrote up to 1000 s, boot 2 up to 250 s (.1.tum); a restart later in boot 2 must
    # go on after .1.tum, not append 1500 s to boot 1's file; a row cut by a crash goes
    for times in ([900.0, 1000.0], [50.0, 250.0]):
        out = TumOutput(tmp_path)
        out.write([est(t) for t in times])
        out.close()
    with open(tmp_path / "T_1_2.pf.1.tum", "a") as f:
        f.write("260.000000 1.5")  # killed mid-row
    out = TumOutput(tmp_path)
    out.write([est(1500.0)])
    out.close()
    assert tum_times(tmp_path / "T_1_2.pf.tum") == [900.0, 1000.0]
    assert tum_times(tmp_path / "T_1_2.pf.1.tum") == [50.0, 250.0, 1500.0]


def test_tum_a_later_boot_gets_its_own_file_whatever_its_times(tmp_path):
    """Times are seconds since the host's boot: a later boot whose first estimate comes at a
    larger uptime than the last boot's last row appended to its file (evo then read one
    trajectory of two boots). Each file names its boot; another boot starts a new file."""
    for boot, times in (("A", [100.0, 101.0]), ("A", [200.0]), ("B", [500.0]), ("C", [900.0])):
        out = TumOutput(tmp_path, boot_id=boot)
        out.write([est(t) for t in times])
        out.close()
    files = ["T_1_2.pf.tum", "T_1_2.pf.1.tum", "T_1_2.pf.2.tum"]
    assert [tum_times(tmp_path / f) for f in files] == [[100.0, 101.0, 200.0], [500.0], [900.0]]
    heads = [(tmp_path / f).read_text().splitlines()[0] for f in files]
    assert heads == ["# boot_id A", "# boot_id B", "# boot_id C"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(files)


def test_tum_a_file_without_a_boot_id_is_an_earlier_boots(tmp_path):
    # written before files named their boot: its times may be another boot's
    (tmp_path / "T_1_2.pf.tum").write_text("10.000000 1 2 0 0 0 0 1\n")
    out = TumOutput(tmp_path, boot_id="A")
    out.write([est(20.0)])
    out.close()
    assert tum_times(tmp_path / "T_1_2.pf.tum") == [10.0]
    assert tum_times(tmp_path / "T_1_2.pf.1.tum") == [20.0]


def test_tum_reopen_after_rotation_names_the_boot_again(tmp_path):
    out = TumOutput(tmp_path / "tum", boot_id="A")
    out.write([est(1.0)])
    (tmp_path / "tum").rename(tmp_path / "tum.1")
    out.reopen()
    out.write([est(2.0)])
    out.close()
    assert (tmp_path / "tum" / "T_1_2.pf.tum").read_text().startswith("# boot_id A\n2.0")


def test_tum_reopen_on_a_full_disk_opens_every_file_again(tmp_path):
    """A file whose buffered row the full disk refuses fails its close: the reopen (SIGHUP)
    must still close the others and open every key's path again, not leave the output
    writing to closed files until the next SIGHUP."""
    out = TumOutput(tmp_path / "tum", boot_id="A")
    out.write([est(1.0), est(1.0, stage="window")])
    out._files[("1", "2", "pf")].close()
    full = out._files[("1", "2", "pf")] = open("/dev/full", "a", encoding="utf-8")
    full.write("1.5 0 0 0 0 0 0 1\n")  # buffered: the disk refuses it at the close
    out.reopen()
    assert full.closed
    out.write([est(2.0), est(2.0, stage="window")])
    out.close()
    for stage in ("pf", "window"):
        rows = (tmp_path / "tum" / f"T_1_2.{stage}.tum").read_text().splitlines()
        assert rows[-1].startswith("2.0"), stage


def test_tum_close_on_a_full_disk_closes_every_file_then_says_so(tmp_path):
    out = TumOutput(tmp_path / "tum", boot_id="A")
    out.write([est(1.0), est(1.0, stage="window")])
    out._files[("1", "2", "pf")].close()
    full = out._files[("1", "2", "pf")] = open("/dev/full", "a", encoding="utf-8")
    full.write("1.5 0 0 0 0 0 0 1\n")  # the first file: its close fails
    other = out._files[("1", "2", "window")]
    with pytest.raises(OSError):
        out.close()
    assert full.closed and other.closed and not out._files


def test_udp_datagram_received_and_split():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    out = UdpOutput("127.0.0.1", rx.getsockname()[1], max_datagram=700)
    out.write([est(float(k)) for k in range(6)])
    got = []
    while len(got) < 6:
        got += json.loads(rx.recv(65536))["estimates"]
    assert [g["t_s"] for g in got] == [float(k) for k in range(6)]
    out.close()
    rx.close()


def test_udp_datagrams_fit_an_ethernet_frame_off_the_host():
    # loopback has a 64 KiB MTU; elsewhere a datagram in IP fragments is lost with any one
    assert UdpOutput("127.0.0.1", 9).max_datagram == 60000
    off_host = UdpOutput("192.0.2.1", 9)  # TEST-NET-1: never routed
    assert off_host.max_datagram == 1472
    off_host.close()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the split at that size
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    out = UdpOutput("127.0.0.1", rx.getsockname()[1], max_datagram=1472)
    out.write([est(float(k)) for k in range(40)])
    sizes, got = [], []
    while len(got) < 40:
        data = rx.recv(65536)
        sizes.append(len(data))
        got += json.loads(data)["estimates"]
    assert max(sizes) <= 1472 and len(sizes) > 1 and len(got) == 40
    out.close()
    rx.close()


@pytest.mark.parametrize("how", ["restart", "sighup"])
def test_file_outputs_drop_a_row_cut_by_a_crash(tmp_path, how):
    """A service killed mid-row leaves a last line without its newline: appending after it
    joined the first new row to it (one unreadable line), on a restart or a reopen."""
    jsonl, csv_path = tmp_path / "e.jsonl", tmp_path / "e.csv"
    outs = [JsonLinesOutput(jsonl), CsvOutput(csv_path)]
    for out in outs:
        out.write([est(1.0)])
    with open(jsonl, "a") as f:
        f.write('{"t_s": 1.5, "robot_')  # cut mid-row
    with open(csv_path, "a") as f:
        f.write("1.500000,1,")
    if how == "sighup":  # the file was not rotated: the same file again
        for out in outs:
            out.reopen()
    else:
        for out in outs:
            out.close()
        outs = [JsonLinesOutput(jsonl), CsvOutput(csv_path)]
    for out in outs:
        out.write([est(2.0)])
        out.close()
    assert [json.loads(x)["t_s"] for x in jsonl.read_text().splitlines()] == [1.0, 2.0]
    with open(csv_path) as f:
        assert [(r["t"], r["degraded"]) for r in csv.DictReader(f)] == [
            ("1.000000", "0"),
            ("2.000000", "0"),
        ]


def test_udp_to_a_broadcast_address_is_sent():
    """A broadcast destination passes the config check; without SO_BROADCAST every send
    failed (EACCES) and was counted as dropped. The loopback's broadcast address is received
    on this host."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("0.0.0.0", 0))
    rx.settimeout(2)
    out = UdpOutput("127.255.255.255", rx.getsockname()[1])
    out.write([est(1.0)])
    assert out.dropped == 0
    assert [g["t_s"] for g in json.loads(rx.recv(65536))["estimates"]] == [1.0]
    out.close()
    rx.close()


def test_tum_a_run_starting_at_the_last_rows_time_gets_its_own_file(tmp_path):
    # evo needs strictly increasing times: a first row equal to the last one of this boot's
    # file cannot go on in it
    for times in ([100.0, 101.0], [101.0, 102.0]):
        out = TumOutput(tmp_path, boot_id="A")
        out.write([est(t) for t in times])
        out.close()
    assert tum_times(tmp_path / "T_1_2.pf.tum") == [100.0, 101.0]
    assert tum_times(tmp_path / "T_1_2.pf.1.tum") == [101.0, 102.0]


def test_udp_two_estimates_too_big_for_one_datagram_go_in_two():
    one = len(json.dumps({"estimates": [est(0.0).to_json()]}).encode())
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    out = UdpOutput("127.0.0.1", rx.getsockname()[1], max_datagram=one + 10)
    out.write([est(0.0), est(1.0)])
    sizes, got = [], []
    while len(got) < 2:
        data = rx.recv(65536)
        sizes.append(len(data))
        got += json.loads(data)["estimates"]
    assert len(sizes) == 2 and max(sizes) <= one + 10
    assert [g["t_s"] for g in got] == [0.0, 1.0]
    out.close()
    rx.close()
