"""The service's output writers from the config: the UDP datagram goes out before any file."""

from __future__ import annotations

from runtime.outputs import CsvOutput, JsonLinesOutput, TumOutput, UdpOutput
from runtime.service import build_outputs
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
