"""The service's output writers from the config: the UDP datagram goes out before any file;
each stage is written as it comes, and a failing write never leaves an epoch half run."""

from __future__ import annotations

import pytest

from runtime.estimator.estimates import PairEstimate
from runtime.outputs import CsvOutput, JsonLinesOutput, TumOutput, UdpOutput
from runtime.service import Service, build_outputs
from tests.fleet_fixtures import fleet_config


def test_udp_is_written_before_the_files(tmp_path):
    config = fleet_config(
        extra=(
            f"outputs: {{jsonl: '{tmp_path / 'e.jsonl'}', csv: '{tmp_path / 'e.csv'}', "
            f"tum: '{tmp_path / 'tum'}', udp: '127.0.0.1:27999', stages: [window]}}\n"
        )
    )
    outputs, stages = build_outputs(config)
    try:
        assert [type(o) for o in outputs] == [UdpOutput, JsonLinesOutput, CsvOutput, TumOutput]
        assert outputs[0].address == ("127.0.0.1", 27999)
        assert stages == ("window",)
    finally:
        for out in outputs:
            out.close()


class _Recorder:
    def __init__(self, fail_at: int | None = None) -> None:
        self.written: list[list[PairEstimate]] = []
        self.fail_at = fail_at

    def write(self, estimates):
        if len(self.written) == self.fail_at:
            raise OSError("disk full")
        self.written.append(list(estimates))

    def reopen(self) -> None: ...

    def close(self) -> None: ...


def _estimate(t_ns: int, stage: str) -> PairEstimate:
    return PairEstimate(t_ns, "a", "b", stage, 1.0, 0.0, 0.0, (0.0,) * 9)


def _stages(log: list[str], t_ns: int):
    for stage in ("ranging", "window", "pf"):
        log.append(f"{stage} computed")
        yield [_estimate(t_ns, stage)]
    log.append("epoch done")


def test_each_stage_is_written_before_the_next_runs_and_epochs_count_once():
    out = _Recorder()
    service = Service(fleet_config(), outputs=[out], output_stages=["window", "pf"])
    log: list[str] = []
    service._emit_stages(_stages(log, 20_000_000))
    service._emit_stages(_stages(log, 40_000_000))
    assert [[e.stage for e in batch] for batch in out.written] == [["window"], ["pf"]] * 2
    assert log.count("epoch done") == 2
    assert service.health.epochs == 2


def test_a_failing_output_is_counted_and_stops_no_other_output():
    failing, healthy = _Recorder(fail_at=0), _Recorder()
    service = Service(fleet_config(), outputs=[failing, healthy])
    log: list[str] = []
    service._emit_stages(_stages(log, 20_000_000))
    assert log == ["ranging computed", "window computed", "pf computed", "epoch done"]
    assert [[e.stage for e in batch] for batch in healthy.written] == [
        ["ranging"],
        ["window"],
        ["pf"],
    ]
    assert service.health.output_errors == {"_Recorder": 3}
    assert "output errors 3" in service.summary()


def test_an_error_while_writing_still_runs_the_epoch_to_its_end():
    class Broken(_Recorder):
        def write(self, estimates):
            raise RuntimeError("a bug")

    service = Service(fleet_config(), outputs=[Broken()])
    log: list[str] = []
    with pytest.raises(RuntimeError, match="a bug"):
        service._emit_stages(_stages(log, 20_000_000))
    assert log == ["ranging computed", "window computed", "pf computed", "epoch done"]


def test_the_health_age_grows_with_long_epochs():
    # 3 s epochs close up to a period plus the latency bound after their data: a fixed 2 s
    # age would find every such service unhealthy between two epochs (and stop the pings)
    assert Service(fleet_config(), outputs=[]).max_data_age_ns == 2_000_000_000
    slow = Service(fleet_config(extra="estimator: {epoch_period_s: 3.0}\n"), outputs=[])
    assert slow.max_data_age_ns == 2 * (3 + 6) * 10**9  # latency bound 2 periods by default


def test_status_says_what_the_outputs_left_out(tmp_path):
    tum = TumOutput(tmp_path / "tum")
    tum.write([PairEstimate(int(t * 1e9), "a", "b", "window", 1.0, 0.0, 0.0, (0.0,) * 9)
               for t in (2.0, 1.0)])  # fmt: skip
    service = Service(fleet_config(), outputs=[tum])
    assert "tum rows skipped 1" in service.summary()
    tum.close()
