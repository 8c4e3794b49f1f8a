"""The table writer: rows checked against the schema, kept when a node is killed, typed Parquet at the end."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from testbed.runs import schema as S
from testbed.runs.tables import SchemaError, Table, finalize, read_table, table_nodes


def tick(k: int, **over):
    return {S.FRAME: k, S.RUN_T: k * 0.1, S.WALL_NS: 10**18 + k, S.STEP_MS: 1.0, S.START_LATE_MS: 0.0,
            S.DEADLINE_MISS: False, S.OBJECTS: 3} | over


def test_rows_go_to_typed_parquet(tmp_path):
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(3):
        t.add(**tick(k, objects=k))
    path = t.close()
    assert path == tmp_path / "tables" / S.WORLD_TICKS / "world-rsu-1.parquet"
    df = pd.read_parquet(path)
    assert df[S.FRAME].tolist() == [0, 1, 2] and df[S.DEADLINE_MISS].dtype == bool
    assert df[S.RUN_T].dtype == np.float64  # 0 (an int in JSON) and 0.1 are one float column
    got = read_table(tmp_path, S.WORLD_TICKS)
    assert got[S.NODE].unique().tolist() == ["world-rsu-1"] and len(got) == 3


def test_a_bad_row_is_refused_naming_table_node_and_column(tmp_path):
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1")
    with pytest.raises(SchemaError) as err:
        t.add(**tick(0, objekts=3))
    assert "world_ticks" in str(err.value) and "world-rsu-1" in str(err.value) and "'objekts'" in str(err.value)
    row = tick(0)
    del row[S.DEADLINE_MISS]
    with pytest.raises(SchemaError, match="world_ticks, node world-rsu-1: row without the required column "
                                          "'deadline_miss'"):
        t.add(**row)
    assert t.count == 0  # nothing refused was kept
    t.close()
    assert len(read_table(tmp_path, S.WORLD_TICKS)) == 0


def test_an_undeclared_table_is_refused_before_any_file(tmp_path):
    with pytest.raises(SchemaError, match=r"'cp_rxx', node cav-1"):
        Table(tmp_path, "cp_rxx", "cav-1")
    assert not (tmp_path / "tables" / "cp_rxx").exists()


def test_a_table_without_rows_is_still_written(tmp_path):
    """An empty file says 'this node wrote nothing'; a missing one says the table was lost."""
    Table(tmp_path, S.CP_RX, "cav-1").close()
    assert (tmp_path / "tables" / S.CP_RX / "cav-1.parquet").is_file()
    assert table_nodes(tmp_path, S.CP_RX) == ["cav-1"] and table_nodes(tmp_path, S.CP_TX) == []
    df = pd.read_parquet(tmp_path / "tables" / S.CP_RX / "cav-1.parquet")
    assert len(df) == 0 and list(df.columns) == list(S.TABLES[S.CP_RX].names)
    assert len(read_table(tmp_path, S.CP_RX)) == 0


def test_a_killed_node_keeps_its_flushed_rows_and_its_empty_tables(tmp_path):
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(4):
        t.add(**tick(k))
    Table(tmp_path, S.PASSES, "world-rsu-1")  # opened, never closed, no row: the node was killed
    jsonl = tmp_path / "tables" / S.WORLD_TICKS / "world-rsu-1.jsonl"
    with open(jsonl, "a", encoding="utf-8") as fh:
        fh.write('{"frame": 4, "run_t": 0.')  # the kill cut the last line
    out = finalize(tmp_path)
    assert {p.name for p in out} == {"world-rsu-1.parquet"} and len(out) == 2
    assert read_table(tmp_path, S.WORLD_TICKS)[S.FRAME].tolist() == [0, 1, 2, 3]
    assert table_nodes(tmp_path, S.PASSES) == ["world-rsu-1"]
    assert not list((tmp_path / "tables").glob("*/*.jsonl"))


def test_finalize_keeps_rows_of_the_wrong_kind_rather_than_lose_them(tmp_path):
    d = tmp_path / "tables" / S.WORLD_TICKS
    d.mkdir(parents=True)
    (d / "world-rsu-1.jsonl").write_text('{"frame": "seven"}\n', encoding="utf-8")
    (out,) = finalize(tmp_path)
    assert pd.read_parquet(out)[S.FRAME].tolist() == ["seven"]


def test_a_table_reopened_after_close_appends_to_the_node_rows(tmp_path):
    """A node that re-executes itself (the RSU after a freeze) or is restarted opens its tables again:
    the rows of its earlier life stay, in order, with their dtypes (before, close() rewrote the node's
    Parquet from the new rows alone)."""
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(3):
        t.add(**tick(k, objects=None if k == 1 else k))
    t.close()
    again = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(3, 5):
        again.add(**tick(k, deadline_miss=True))
    again.close()
    got = read_table(tmp_path, S.WORLD_TICKS)
    assert got[S.FRAME].tolist() == [0, 1, 2, 3, 4]
    assert got[S.DEADLINE_MISS].tolist() == [False, False, False, True, True]
    assert got[S.OBJECTS].isna().tolist() == [False, True, False, False, False]
    assert table_nodes(tmp_path, S.WORLD_TICKS) == ["world-rsu-1"]


def test_a_table_reopened_on_flushed_lines_appends_to_them(tmp_path):
    """The re-executed RSU: its earlier life flushed its rows as JSON lines and never closed."""
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(2):
        t.add(**tick(k))
    t.flush()  # and the process is replaced: no close()
    again = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    again.add(**tick(2))
    again.close()
    assert read_table(tmp_path, S.WORLD_TICKS)[S.FRAME].tolist() == [0, 1, 2]


def test_a_reopen_cut_before_the_parquet_went_keeps_each_row_once(tmp_path):
    """Cut between the rename of the JSON lines and the removal of the Parquet file: both hold the same
    rows, and finalize (which drops a Parquet file beside its lines) reads them once."""
    t = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    for k in range(2):
        t.add(**tick(k))
    parquet = t.close()
    kept = parquet.read_bytes()
    again = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    again.flush()
    parquet.write_bytes(kept)  # as if the process died before the unlink
    again2 = Table(tmp_path, S.WORLD_TICKS, "world-rsu-1", flush_s=0.0)
    again2.add(**tick(2))
    again2.close()
    assert read_table(tmp_path, S.WORLD_TICKS)[S.FRAME].tolist() == [0, 1, 2]
