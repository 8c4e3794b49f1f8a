"""``ldt run --mcap`` and ``ldt twin record --mcap`` refuse a bad output before anything runs."""

from __future__ import annotations

import pytest

from testbed.cli import main


@pytest.mark.parametrize("name,why", [("no/such/dir/x.mcap", "does not exist"), ("taken.mcap", "exists"),
                                      ("x.bag", "end in .mcap")])
def test_a_bad_mcap_output_stops_ldt_run_before_the_run(tmp_path, capsys, name, why) -> None:
    (tmp_path / "taken.mcap").write_bytes(b"")
    out = tmp_path / "run"
    assert main(["run", "--duration", "2", "--no-progress", "--out", str(out), "--mcap", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert why in err and "--mcap" in err
    assert not out.exists()  # no run folder, no node started


def test_a_bad_mcap_output_stops_twin_record_before_sumo(tmp_path, capsys) -> None:
    assert main(["twin", "record", "--intersection", "1", "--minutes", "0.1", "--out", str(tmp_path / "log.parquet"),
                 "--mcap", str(tmp_path / "nope" / "x.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "log.parquet").exists()
