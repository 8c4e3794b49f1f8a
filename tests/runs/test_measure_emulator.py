"""The run's emulator error as measure reads it: the link_timing rows, the paths each KPI's samples crossed."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from testbed.runs import schema as S
from testbed.runs.measure import ERROR_STATISTIC, KPI_PATHS, LinkTiming, emulator_error, measure
from testbed.runs.reader import open_run
from tests.run_folders import fixture_with_link_timing


def row(link: str, direction: str, transport: str, **over) -> dict:
    return {S.LINK: link, S.DIRECTION: direction, S.TRANSPORT: transport, S.RELEASE: "compiled", S.PACKETS: 100,
            S.DELIVERED: 97, S.EMULATED_DROPS: 2, S.KERNEL_DROPS: 1, S.SEND_ERRORS: 0, S.LATE: 4, S.LATE_AFTER_MS: 1.0,
            S.ERR_P50_MS: 0.05, S.ERR_P99_MS: 0.4, S.ERR_MAX_MS: 1.5} | over


def run_with(tmp_path: Path, rows: list[dict], downloads: dict | None = None) -> Path:
    run = fixture_with_link_timing(tmp_path, rows)
    if downloads is not None:  # the fixture's one download, with the bytes per transport replaced
        import pandas as pd

        path = next((run / "tables" / S.DOWNLOADS).glob("*.parquet"))
        df = pd.read_parquet(path)
        for col, v in downloads.items():
            df[col] = v
        df.to_parquet(path)
    return run


def test_link_timing_fields_are_the_tables_columns():
    """A renamed or added column of the declared table breaks here, not in a verdict."""
    declared = [c.name for c in S.schema_of(S.LINK_TIMING).columns]
    assert list(LinkTiming.COLUMNS) == declared == [f.name for f in dataclasses.fields(LinkTiming)]


def test_measure_reads_the_links_nodes_table(tmp_path):
    run = run_with(tmp_path, [row("cav-1.wifi", "down", "udp"), row("cav-1.wifi", "up", "udp", **{S.LATE: None}),
                              row("cav-1.mmwave", "down", "tcp", **{S.ERR_P99_MS: None})])
    m = measure(open_run(run))
    assert m.emulator.measured and len(m.emulator.links) == 3
    wifi = m.emulator.links[0]
    assert (wifi.faults, wifi.late, wifi.error_ms("p99"), wifi.name) == (1, 4, 0.4, "cav-1.wifi udp down")
    assert m.emulator.links[1].late is None  # a log without scheduled egress: unknown, not 0
    assert m.emulator.links[2].error_ms("p99") is None and math.isnan(m.emulator.links[2].err_p99_ms)
    assert m.summary()["emulator"][0][S.ERR_MAX_MS] == 1.5
    k = m.kpis()
    assert k["cp.latency_ms"].emulator.error_ms("p99") == pytest.approx(0.4)
    assert k["cp.reliability"].emulator.faults == 1  # the down rows only: CP goes RSU -> CAV
    # the mmWave link has no "up" row: the download's round trip is not measured, and says which row it lacks
    dl = k["download.latency_ms"].emulator
    assert not dl.measured and "cav-1.mmwave up" in dl.note


def test_a_table_without_rows_is_measured_and_names_what_it_lacks(tmp_path):
    run = run_with(tmp_path, [])
    e = emulator_error(open_run(run))
    assert e.measured and e.links == ()
    k = measure(open_run(run)).kpis()["cp.latency_ms"].emulator
    assert not k.measured and "no link_timing row for cav-1.wifi udp down" in k.note


def test_a_download_is_weighed_on_the_links_that_carried_its_bytes(tmp_path):
    """Bytes over mmWave and the Wi-Fi TCP relay: both links' round trips are paths; the Wi-Fi one is its TCP
    relay, not the UDP one CP crosses; the worst path counts."""
    rows = [row("cav-1.wifi", "down", "udp", **{S.ERR_MAX_MS: 50.0}),
            row("cav-1.wifi", "up", "tcp", **{S.ERR_MAX_MS: 2.0}),
            row("cav-1.wifi", "down", "tcp", **{S.ERR_MAX_MS: 3.0}),
            row("cav-1.mmwave", "up", "tcp", **{S.ERR_MAX_MS: 1.0}),
            row("cav-1.mmwave", "down", "tcp", **{S.ERR_MAX_MS: 1.0})]
    both = measure(open_run(run_with(tmp_path / "a", rows, {"bytes_mmwave": 1000, "bytes_wifi": 500}))).kpis()
    e = both["download.latency_ms"].emulator
    assert e.measured and e.error_ms("max") == pytest.approx(5.0)
    assert e.basis("max") == ("emulator error max of cav-1.mmwave tcp up + cav-1.mmwave tcp down, "
                              "cav-1.wifi tcp up + cav-1.wifi tcp down")
    mm = measure(open_run(run_with(tmp_path / "b", rows, {"bytes_mmwave": 1000, "bytes_wifi": 0}))).kpis()
    assert mm["download.loaded_latency_ms"].emulator.error_ms("max") == pytest.approx(2.0)


def test_every_statistic_has_an_error_to_weigh_and_every_path_kpi_is_a_kpi():
    from testbed.kpi.requirements import KPIS, STATISTICS

    assert set(ERROR_STATISTIC) == set(STATISTICS) and set(ERROR_STATISTIC.values()) <= {"p50", "p99", "max"}
    assert set(KPI_PATHS) <= set(KPIS)
