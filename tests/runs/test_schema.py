"""The run folder's table schemas: every table declared once, rows checked, columns typed on reading."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from testbed.runs import schema as S
from testbed.runs.schema import TABLES, SchemaError, schema_of, tables_markdown

FIXTURE = Path(__file__).parents[1] / "fixtures" / "run-small"


def cp_rx_row(**over):
    row = {S.CAV: "cav-1", S.RSU: "rsu-1", S.SEQ: 1, S.FRAME: 3, S.SEND_NS: 10, S.RECV_NS: 20, S.LATENCY_MS: 1e-5,
           S.BYTES: 3456, S.OBJECTS: 50, S.DISTANCE_M: None}
    return row | over


def test_every_table_the_nodes_write_is_declared_with_units_and_meanings():
    assert set(TABLES) == {S.CP_TX, S.CP_RX, S.CP_DIRECT, S.CP_REJECTS, S.CAPACITY, S.CAV_STATE, S.DOWNLOADS,
                           S.DOWNLOAD_CHUNKS, S.LINK_STATE, S.WORLD_TICKS, S.PASSES, S.AGENT_SERVED, S.CP_FUSED,
                           S.RSU_STALLS, S.RSU_REFUSED, S.LINK_TIMING}
    for t in TABLES.values():
        assert t.columns and t.row and t.writer
        for c in t.columns:
            assert c.kind in S.KINDS and c.meaning
            if c.name.endswith("_ns"):
                assert c.kind == "int" and c.unit == "ns", (t.name, c.name)
            if c.name.endswith("_ms"):
                assert c.kind == "float" and c.unit == "ms", (t.name, c.name)
    assert TABLES[S.DOWNLOADS].column(S.LATENCY_TO_LAST_BYTE_MS).unit == "ms"
    md = tables_markdown()
    assert all(f"`{name}`" in md for name in TABLES) and "| `latency_to_last_byte_ms` | float | ms |" in md


def test_the_recorded_run_holds_only_declared_columns():
    """Every column of the recorded fixture's tables is declared (its writer predates the schema)."""
    for path in sorted(FIXTURE.glob("tables/*/*.parquet")):
        t = schema_of(path.parent.name)
        extra = set(pd.read_parquet(path).columns) - set(t.names) - {S.NODE}
        assert not extra, (path, extra)


def test_a_row_is_checked_against_its_table():
    t = TABLES[S.CP_RX]
    t.check_row(cp_rx_row(), "cav-1")  # a declared row passes, a None value included
    with pytest.raises(SchemaError) as err:
        t.check_row(cp_rx_row(latency=3.0), "cav-1")
    assert "cp_rx" in str(err.value) and "cav-1" in str(err.value) and "'latency'" in str(err.value)
    row = cp_rx_row()
    del row[S.RECV_NS]
    with pytest.raises(SchemaError, match=r"cp_rx, node cav-7: row without the required column 'recv_ns'"):
        t.check_row(row, "cav-7")
    # an optional column may be left out, an undeclared one may not
    dl = TABLES[S.DOWNLOADS]
    dl.check_row({S.CAV: "c", S.RSU: "r", S.NAME: "", S.OK: False, S.REASON: "no agent offered",
                  S.T_REQUEST_NS: 1}, "c")
    with pytest.raises(SchemaError, match="bytes_laser"):
        dl.check_row({S.CAV: "c", S.RSU: "r", S.NAME: "", S.OK: False, S.REASON: "", S.T_REQUEST_NS: 1,
                      "bytes_laser": 3}, "c")


def test_an_undeclared_table_is_refused_by_name():
    with pytest.raises(SchemaError) as err:
        schema_of("cp_rxx", "cav-3")
    assert "'cp_rxx'" in str(err.value) and "cav-3" in str(err.value) and S.CP_RX in str(err.value)


def test_columns_are_typed_as_declared():
    t = TABLES[S.CP_RX]
    df = pd.DataFrame([cp_rx_row(distance_m=None, latency_ms=2), cp_rx_row(seq=2, distance_m=10, latency_ms=3)])
    typed = t.typed(df)
    assert typed[S.LATENCY_MS].dtype == np.float64 and typed[S.DISTANCE_M].dtype == np.float64
    assert typed[S.SEQ].dtype == np.int64 and np.isnan(typed[S.DISTANCE_M].iloc[0])
    # an int column with a gap reads as float with NaN; a bool with a gap keeps None
    ticks = TABLES[S.WORLD_TICKS].typed(pd.DataFrame({S.FRAME: [0, 1], S.CONTROL_FRAME: [None, 0],
                                                      S.CONTROL_ON_TIME: [None, False]}))
    assert ticks[S.CONTROL_FRAME].dtype == np.float64 and ticks[S.CONTROL_ON_TIME].tolist() == [None, False]
    # a required column an older writer did not write is there, empty; an optional one is not added
    assert S.DEADLINE_MISS in ticks and ticks[S.DEADLINE_MISS].isna().all() and S.V_R not in ticks
    empty = t.empty()
    assert list(empty.columns) == [S.NODE, *t.names] and len(empty) == 0
    assert empty[S.SEQ].dtype == np.int64 and empty[S.LATENCY_MS].dtype == np.float64


def test_a_declaration_with_a_duplicate_column_is_refused():
    with pytest.raises(SchemaError):
        S.TableSchema("t", "w", "r", (S.Column("a", "int", "", "x"), S.Column("a", "int", "", "y")))
    with pytest.raises(SchemaError):
        S.TableSchema("t", "w", "r", (S.Column("a", "complex", "", "x"),))
