"""Ordinary bad arguments and mismatched inputs on the command line: a clear message naming the
file, key or argument, a non-zero exit, no traceback (real subprocesses on a simulated
recording)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests import cli

ROOT = Path(__file__).resolve().parents[1]


def relpose(*args: str) -> subprocess.CompletedProcess[str]:
    return cli.relpose(*args, timeout_s=120)


def clean_error(proc: subprocess.CompletedProcess[str], code: int | None = 2) -> str:
    """stderr of a run that failed with ``code`` (None: any non-zero code) without a traceback."""
    assert proc.returncode != 0 if code is None else proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s simulated three-robot session: recording.mcap + fleet.yaml."""
    out = tmp_path_factory.mktemp("sim")
    proc = relpose("sim", "paper_tc2", "--duration", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


# --- replay: device names that do not match the recording ---------------------------------


def test_replay_with_no_matching_device_warns_and_fails(sim_dir: Path, tmp_path: Path) -> None:
    text = (sim_dir / "fleet.yaml").read_text().replace("name: robot", "name: other")
    (tmp_path / "fleet.yaml").write_text(text)
    out = tmp_path / "est.csv"
    err = clean_error(
        relpose(
            "replay",
            str(sim_dir / "recording.mcap"),
            "--config",
            str(tmp_path / "fleet.yaml"),
            "--out",
            str(out),
        ),
        code=1,
    )
    assert "recording devices match no device of the config" in err
    assert "robot1-uwb0 (" in err and "config devices: other1-odom, other1-uwb0," in err
    assert "config devices without data in the recording: other1-odom, other1-uwb0," in err
    assert "nothing was estimated (no recorded device matches the config)" in err


def test_replay_of_a_recording_without_device_data_says_so(sim_dir: Path, tmp_path: Path) -> None:
    # A run whose devices were all absent records its devices and config but no chunk; the
    # replay had said "no recorded device matches the config", though every device matched.
    from drivers.recording import RecordingWriter

    rec = tmp_path / "empty.mcap"
    with RecordingWriter(rec, config_yaml=(sim_dir / "fleet.yaml").read_text()) as w:
        w.add_device("robot1-uwb0", driver="linktrack", robot="robot1", port="/dev/null")
    err = clean_error(relpose("replay", str(rec), "--out", str(tmp_path / "est.csv")), code=1)
    assert "nothing was estimated (the recording holds no device data)" in err
    assert "no recorded device matches" not in err


def test_replay_with_one_renamed_device_warns_and_estimates(sim_dir: Path, tmp_path: Path) -> None:
    text = (sim_dir / "fleet.yaml").read_text().replace("name: robot2-uwb5", "name: r2-uwb5")
    (tmp_path / "fleet.yaml").write_text(text)
    proc = relpose(
        "replay",
        str(sim_dir / "recording.mcap"),
        "--config",
        str(tmp_path / "fleet.yaml"),
        "--out",
        str(tmp_path / "est.csv"),
    )
    assert proc.returncode == 0, proc.stderr
    assert "match no device of the config, their data was ignored: robot2-uwb5 (" in proc.stderr
    assert "config devices without data in the recording: r2-uwb5;" in proc.stderr
    assert "robot1-uwb0" not in proc.stderr.split("ignored:")[1].split(";")[0]


def test_replay_matching_config_gives_no_warning(sim_dir: Path, tmp_path: Path) -> None:
    proc = relpose("replay", str(sim_dir / "recording.mcap"), "--out", str(tmp_path / "e.csv"))
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr


# --- unusable output paths, refused before the work ----------------------------------------


def test_unusable_output_paths(sim_dir: Path, tmp_path: Path) -> None:
    rec = str(sim_dir / "recording.mcap")
    err = clean_error(relpose("replay", rec, "--out", str(tmp_path)))
    assert f"--out {tmp_path}: is a folder, expected a file name" in err
    err = clean_error(relpose("replay", rec, "--out", str(tmp_path / "no" / "e.csv")))
    assert f"folder {tmp_path / 'no'} does not exist" in err
    blocker = tmp_path / "file"
    blocker.write_text("")
    err = clean_error(relpose("sim", "paper_tc2", "--out", str(blocker)))
    assert f"--out {blocker}: exists and is not a folder" in err
    err = clean_error(relpose("sim", "paper_tc2", "--out", str(blocker / "sub")))
    assert f"--out {blocker / 'sub'}: cannot create the folder" in err
    err = clean_error(
        relpose("dataset", "murp", str(tmp_path), "--trial", "1", "--out", str(blocker))
    )
    assert "exists and is not a folder" in err
    err = clean_error(relpose("calibrate", "solve", rec, "--out", str(blocker)))
    assert "exists and is not a folder" in err


def test_replay_refuses_to_write_over_its_inputs(sim_dir: Path, tmp_path: Path) -> None:
    """``--out`` naming the recording (or the config) would truncate it before it is read."""
    rec, cfg = tmp_path / "rec.mcap", tmp_path / "fleet.yaml"
    rec.write_bytes((sim_dir / "recording.mcap").read_bytes())
    cfg.write_text((sim_dir / "fleet.yaml").read_text())
    for out, clash in ((rec, rec), (cfg, cfg), (tmp_path / "link.csv", rec)):
        if out.name == "link.csv":
            out.symlink_to(rec)
        size = clash.stat().st_size
        err = clean_error(relpose("replay", str(rec), "--config", str(cfg), "--out", str(out)))
        assert f"--out {out}: is an input ({clash})" in err
        assert clash.stat().st_size == size


# --- calibrate ----------------------------------------------------------------------------


def test_calibrate_solve_unknown_robot(sim_dir: Path, tmp_path: Path) -> None:
    err = clean_error(
        relpose(
            "calibrate",
            "solve",
            str(sim_dir / "recording.mcap"),
            "--robots",
            "robot1,7",
            "--out",
            str(tmp_path / "cal"),
        )
    )
    assert "--robots: unknown robot '7' (known: robot1, robot2, robot3)" in err


def test_calibrate_solve_that_cannot_determine_the_layout_says_what_it_read(
    sim_dir: Path, tmp_path: Path
) -> None:
    # A recording without segment markers or /truth/<robot> (a plain relpose run) gives no
    # pose to any range between robots; the refusal ("lacks pose diversity") had come alone,
    # without the summary that counts those ranges.
    from drivers.recording import RecordingReader, RecordingWriter

    src = RecordingReader(sim_dir / "recording.mcap")
    rec = tmp_path / "no-truth.mcap"
    with RecordingWriter(rec, config_yaml=src.config_yaml) as w:
        for d in src.devices.values():
            w.add_device(d.name, driver=d.driver, robot=d.robot, port=d.port, options=d.options)
        for device, t_ns, data in src.chunks():
            w.write_chunk(device, t_ns, data)
    err = clean_error(relpose("calibrate", "solve", str(rec), "--out", str(tmp_path / "c")), 3)
    lines = err.strip().splitlines()
    assert lines[-1].startswith("error: cannot calibrate:"), err
    assert any(f"{rec}: " in line and " no known pose)" in line for line in lines[:-1]), err


def test_calibrate_check_names_the_calibration_file(sim_dir: Path, tmp_path: Path) -> None:
    rec = str(sim_dir / "recording.mcap")
    cal = tmp_path / "r9.yaml"
    cal.write_text(
        "schema: relpose.calibration/v1\nrobot_id: '9'\n"
        "nodes:\n  - {id: 0, offset_in_body_frame_m: [0.1, 0, 0]}\n"
    )
    err = clean_error(relpose("calibrate", "check", rec, "--calibration", str(cal)))
    assert f"{cal}:2: robot_id: unknown robot '9' in {rec}:config (known: robot1" in err
    cal.write_text(cal.read_text().replace("'9'", "robot1"))
    err = clean_error(relpose("calibrate", "check", rec, "--calibration", str(cal)))
    assert f"{cal}:3: nodes: robot 'robot1': calibration node ids [0] do not match" in err
    cal.write_bytes(b"schema: relpose.calibration/v1\nrobot_id: \xff\n")
    err = clean_error(relpose("calibrate", "check", rec, "--calibration", str(cal)))
    assert f"{cal}:2: <file>: not UTF-8 text at byte 41" in err


def test_config_check_names_fleet_reference_and_calibration_key(tmp_path: Path) -> None:
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "r2.yaml").write_text(
        "schema: relpose.calibration/v1\nrobot_id: r2\n"
        "nodes:\n  - {id: 7, offset_in_body_frame_m: [0.1, 0, 0], range_bias_m: .nan}\n"
    )
    (tmp_path / "fleet.yaml").write_text(
        "robots:\n"
        "  - {id: r1, body_height_m: 0.3, nodes: [{id: 0, offset_m: [0, 0, 0]}]}\n"
        "  - id: r2\n    body_height_m: 0.3\n    calibration: cal/r2.yaml\n"
        "    nodes: [{id: 7}]\n"
    )
    err = clean_error(relpose("config", "check", str(tmp_path / "fleet.yaml")), code=None)
    assert (
        f"{tmp_path / 'fleet.yaml'}:5: robots[1].calibration (robot 'r2'): "
        f"{tmp_path / 'cal' / 'r2.yaml'}:4: nodes[0].range_bias_m: must be finite, got nan"
    ) in err


RECORD_FLEET = """
robots:
  - {id: a, body_height_m: 0.3, nodes: [{id: 0, offset_m: [0, 0, 0]}]}
  - {id: b, body_height_m: 0.3, nodes: [{id: 1, offset_m: [0, 0, 0]}]}
devices:
  - {name: uwb0, driver: linktrack, url: /dev/relpose-test-absent, robot: a, node_id: 0}
"""


@pytest.mark.parametrize(
    ("poses", "message"),
    [
        ("- {a: 5}\n", "poses.yaml:1: poses[0].a: expected a list, got '5'"),
        ("- 5\n", "poses.yaml:1: poses[0]: expected a mapping robot -> [x, y, theta]"),
        ("- {a: [0, 0]}\n", "poses.yaml:1: poses[0].a: expected 3 numbers, got 2"),
        ("- {a: [0, 0, 0]}\n- {c: [0, 0, 0]}\n", "poses.yaml:2: poses[1].c: unknown robot"),
        ("- {a: [0, 0, .nan]}\n- {}\n", "poses.yaml:1: poses[0].a[2]: must be finite"),
        ("- {a: [0, 0, 0]}\n", "1 pose sets for --segments 2"),
    ],
)
def test_calibrate_record_refuses_bad_poses(tmp_path: Path, poses: str, message: str) -> None:
    (tmp_path / "fleet.yaml").write_text(RECORD_FLEET)
    (tmp_path / "poses.yaml").write_text(poses)
    args = ["--config", str(tmp_path / "fleet.yaml"), "--segments", "2"]
    out = tmp_path / "cal.mcap"
    err = clean_error(
        relpose(
            "calibrate", "record", *args, "--out", str(out), "--poses", str(tmp_path / "poses.yaml")
        )
    )
    assert message in err
    assert not out.exists()


def test_calibrate_record_refuses_bad_out_and_prompt(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text(RECORD_FLEET)
    args = ["calibrate", "record", "--config", str(tmp_path / "fleet.yaml")]
    missing = tmp_path / "missing"
    err = clean_error(relpose(*args, "--out", str(missing / "cal.mcap")))
    assert f"--out {missing / 'cal.mcap'}: folder {missing} does not exist" in err
    err = clean_error(relpose(*args, "--out", str(tmp_path / "c.mcap"), "--prompt", "pose {idx}"))
    assert "--prompt 'pose {idx}': unknown field {idx} (use {index} and {count})" in err
    err = clean_error(relpose(*args, "--out", str(tmp_path / "c.mcap"), "--prompt", "pose {"))
    assert "--prompt 'pose {'" in err


# --- numeric options checked by argparse (they had raised deep inside, or printed NaN) ------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--sigma", "0"), "argument --sigma: must be > 0, got '0'"),
        (("--sigma", "nan"), "argument --sigma: must be finite, got 'nan'"),
        (("--side", "0"), "argument --side: must be > 0, got '0'"),
        (("--trials", "0"), "argument --trials: must be >= 1, got '0'"),
        (("--heading-deg", "inf"), "argument --heading-deg: must be finite, got 'inf'"),
    ],
)
def test_experiment_crlb_refuses_values_it_cannot_compute_with(args, message) -> None:
    assert message in clean_error(relpose("experiment", "crlb", *args, "--json"))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("sim", "paper_tc2", "--out", "{tmp}/s", "--duration", "inf"), "must be finite"),
        (("sim", "paper_tc2", "--out", "{tmp}/s", "--duration", "nan"), "must be finite"),
        (("sim", "paper_tc2", "--out", "{tmp}/s", "--live", "--speed", "0"), "must be > 0"),
        # a negative seed had stopped with numpy's "expected non-negative integer"
        (("sim", "paper_tc2", "--out", "{tmp}/s", "--seed", "-1"), "argument --seed: must be >= 0"),
        (("experiment", "table2", "--seed", "-3"), "argument --seed: must be >= 0, got '-3'"),
        (("replay", "{tmp}/file", "--out", "{tmp}/e.csv", "--seed", "-2"), "--seed: must be >= 0"),
        (("bench", "decode", "--repeat", "0"), "argument --repeat: must be >= 1"),
        (("bench", "decode", "--chunk-bytes", "0"), "argument --chunk-bytes: must be >= 1"),
        # these had been a ValueError traceback (table1, table2, bench sim/replay/memory/fleet/
        # pipeline, decode --peers 300) or ran and reported nonsense (mavlink-udp with 0
        # robots, decode --peers -1 or --megabytes -5, experiment murp --window 0 silently
        # taking the config's window)
        (("experiment", "table2", "--duration", "-1"), "argument --duration: must be > 0"),
        (("experiment", "table1", "--windows", "0"), "argument --windows: must be >= 1"),
        (("experiment", "murp", "{tmp}", "--window", "0"), "argument --window: must be >= 1"),
        (("bench", "sim", "--duration", "-1"), "argument --duration: must be > 0"),
        (("bench", "replay", "--duration", "0"), "argument --duration: must be > 0"),
        (("bench", "memory", "--minutes", "nan"), "argument --minutes: must be finite"),
        (("bench", "fleet", "--robots", "0"), "argument --robots: must be >= 1"),
        (("bench", "mavlink-udp", "--robots", "0"), "argument --robots: must be >= 1"),
        (("bench", "mavlink-udp", "--rate-hz", "0"), "argument --rate-hz: must be > 0"),
        (("bench", "pipeline", "--robots", "0"), "argument --robots: must be >= 1"),
        (("bench", "pipeline", "--epochs", "0"), "argument --epochs: must be >= 1"),
        (("bench", "pipeline", "--warmup", "-1"), "argument --warmup: must be >= 0"),
        (("bench", "decode", "--peers", "300"), "argument --peers: must be <= 255"),
        (("bench", "decode", "--peers", "-1"), "argument --peers: must be >= 1"),
        (("bench", "decode", "--megabytes", "-5"), "argument --megabytes: must be > 0"),
        # a loss scipy does not know had been found by scipy, after the recordings were
        # decoded (calibrate murp: after converting every trial into OUT/trials/)
        (
            ("calibrate", "solve", "{tmp}/file", "--out", "{tmp}", "--loss", "cauchyy"),
            "argument --loss: invalid choice: 'cauchyy'",
        ),
        (
            ("calibrate", "murp", "{tmp}", "--out", "{tmp}/cal", "--loss", "Cauchy"),
            "argument --loss: invalid choice: 'Cauchy'",
        ),
        (("demo", "--out", "{tmp}/file"), "exists and is not a folder"),
        (("demo", "--scenario", "nonexist", "--out", "{tmp}/d"), "presets:"),
    ],
)
def test_option_values_that_cannot_work_are_refused_before_any_work(tmp_path, args, message):
    # Each had been a traceback, some after a recording was written (found in review).
    (tmp_path / "file").write_text("")
    proc = relpose(*(a.replace("{tmp}", str(tmp_path)) for a in args))
    assert message in clean_error(proc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing made


@pytest.mark.parametrize(
    ("args", "message"),
    [
        # run: NaN and inf had been an OverflowError/ValueError traceback after the ports
        # were opened; 0 and a negative time ran no epoch and exited 0
        (("run", "--duration", "nan"), "argument --duration: must be finite, got 'nan'"),
        (("run", "--duration", "inf"), "argument --duration: must be finite, got 'inf'"),
        (("run", "--duration", "0"), "argument --duration: must be > 0, got '0'"),
        (("run", "--ready-timeout", "-1"), "argument --ready-timeout: must be >= 0, got '-1'"),
        (("run", "--ready-timeout", "nan"), "argument --ready-timeout: must be finite"),
        # decode: NaN seconds was ignored (it ran until Ctrl-C), a baud rate < 1 retried the
        # port for ever ("Not a valid baudrate")
        (("decode", "/dev/relpose-none", "--seconds", "nan"), "argument --seconds: must be finite"),
        (("decode", "/dev/relpose-none", "--seconds", "-1"), "argument --seconds: must be > 0"),
        (("decode", "/dev/relpose-none", "--baudrate", "0"), "argument --baudrate: must be >= 1"),
        # a URL no source opens had been retried as a file name until Ctrl-C
        (("decode", "udp:0.0.0.0:14550"), "udp:0.0.0.0:14550: unknown URL prefix udp:"),
    ],
)
def test_run_and_decode_refuse_times_and_baud_rates_that_cannot_work(tmp_path, args, message):
    (tmp_path / "fleet.yaml").write_text(
        "robots:\n  - {id: a, body_height_m: 0.3, nodes: [{id: 0, offset_m: [0, 0, 0]}]}\n"
        "devices:\n  - {name: u0, driver: linktrack, url: /dev/relpose-none, robot: a}\n"
    )
    extra = ("--config", str(tmp_path / "fleet.yaml")) if args[0] == "run" else ()
    proc = cli.relpose(*args[:1], *extra, *args[1:], timeout_s=60)
    assert message in clean_error(proc)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fleet.yaml"]


@pytest.mark.parametrize(
    "args",
    [
        ("config", "check", "{sim}/fleet.yaml"),
        ("eval", "{sim}/est.csv", "--truth", "{sim}/recording.mcap"),
        ("eval", "{sim}/est.csv", "--truth", "{sim}/recording.mcap", "--json"),
    ],
)
def test_a_reader_that_closes_stdout_gets_no_traceback(sim_dir: Path, tmp_path: Path, args):
    # `relpose eval ... | head` had ended in a BrokenPipeError traceback (relpose decode
    # alone handled it); the read end is closed before the command writes a byte.
    proc = relpose("replay", str(sim_dir / "recording.mcap"), "--out", str(tmp_path / "est.csv"))
    assert proc.returncode == 0, proc.stderr
    argv = [a.replace("{sim}/est", f"{tmp_path}/est").replace("{sim}", str(sim_dir)) for a in args]
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_a_broken_pipe_that_is_not_stdout_is_not_taken_for_a_reader_gone(monkeypatch):
    """Only stdout's reader going away ends a command quietly: another pipe or socket that
    breaks is the command's error (it had been exit 0)."""
    import argparse

    from runtime import cli as runtime_cli

    def broken(args):
        raise BrokenPipeError("a socket")

    parser = argparse.ArgumentParser()
    parser.add_argument("--verbose", action="store_true")
    parser.set_defaults(func=broken)
    monkeypatch.setattr(runtime_cli, "build_parser", lambda: parser)
    with pytest.raises(BrokenPipeError):
        runtime_cli._main([])


def test_decode_with_another_driver_does_not_take_the_recorded_drivers_options(
    sim_dir: Path,
) -> None:
    # `--driver linktrack` on a MAVLink device had passed the recorded message_set option to
    # the LinkTrack decoder: "unknown option", although the user gave none.
    proc = relpose(
        "decode", str(sim_dir / "recording.mcap"), "--device", "robot1-odom", "--driver",
        "linktrack",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "unknown option" not in proc.stderr


def test_replay_refuses_to_write_over_another_recording(sim_dir: Path, tmp_path: Path) -> None:
    """``--out`` naming a recording that is not an input (``run.mcap`` for ``run.1.mcap``, a
    slip of the tab key) truncated it to a CSV (found in review)."""
    rec, other = tmp_path / "run.1.mcap", tmp_path / "run.mcap"
    rec.write_bytes((sim_dir / "recording.mcap").read_bytes())
    other.write_bytes(rec.read_bytes())
    err = clean_error(relpose("replay", str(rec), "--out", str(other)))
    assert f"--out {other}: is an MCAP recording, not overwritten" in err
    assert other.read_bytes() == rec.read_bytes()
    # a pipe is not opened to look for the magic (that read waited for a writer for ever):
    # the CSV writer says what is wrong with it
    err = clean_error(relpose("replay", str(rec), "--out", "/dev/stdout"))
    assert "--out /dev/stdout:" in err and "is an MCAP recording" not in err
    csv = tmp_path / "est.csv"
    csv.write_text("an older file\n")  # anything else is replaced as before
    assert relpose("replay", str(rec), "--out", str(csv)).returncode == 0
    assert csv.read_text().startswith("t,robot_i,robot_j,")
