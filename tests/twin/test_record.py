"""Recording human driving end to end: world -> RSU perception -> object log -> load, show."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from testbed.twin.frame import CATEGORIES, DIRECTIONS
from testbed.twin.record import record
from testbed.twin.schema import REQUIRED, load_log, load_log_with_metadata

LDT = [sys.executable, "-m", "testbed.cli"]


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "i1.parquet"
    result = record(1, "mixed", minutes=3.0, seed=5, out=out, progress=False)
    return out, result


def test_recording_writes_the_schema_with_metadata(short_log):
    out, result = short_log
    df, meta = load_log_with_metadata(out)
    assert set(REQUIRED) <= set(df.columns)
    assert len(df) == result.rows > 0
    assert result.frames == 1800
    assert set(df["category"].unique()) <= set(CATEGORIES)
    assert set(df["direction"].unique()) <= set(DIRECTIONS)
    assert meta["intersection"] == "intersection-1" and meta["seed"] == 5 and meta["density"] == "mixed"
    # 10 Hz frames, t in seconds
    frames = df.groupby("frame")["t"].first()
    assert np.allclose(np.diff(frames.index.to_numpy()) * 0.1, np.diff(frames.to_numpy()), atol=1e-6)


def test_recording_is_seeded(tmp_path):
    a = record(2, "middle", minutes=0.5, seed=3, out=tmp_path / "a.parquet", progress=False)
    b = record(2, "middle", minutes=0.5, seed=3, out=tmp_path / "b.parquet", progress=False)
    record(2, "middle", minutes=0.5, seed=4, out=tmp_path / "c.parquet", progress=False)
    da, db, dc = (load_log(tmp_path / f"{n}.parquet") for n in "abc")
    pd.testing.assert_frame_equal(da, db)
    assert a.rows == b.rows
    assert not (len(da) == len(dc) and da[["x", "y"]].equals(dc[["x", "y"]]))


def test_csv_format(tmp_path):
    out = tmp_path / "log.csv"
    record(1, "low", minutes=0.3, seed=1, out=out, progress=False)
    df = load_log(out)
    assert len(df) > 0 and "direction" in df.columns


def test_interrupted_recording_keeps_what_it_has(tmp_path, monkeypatch):
    from testbed.twin import world as world_module

    real_step = world_module.SumoWorld.step
    calls = {"n": 0}

    def step(self):
        calls["n"] += 1
        if calls["n"] > 300:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(world_module.SumoWorld, "step", step)
    out = tmp_path / "cut.parquet"
    with pytest.raises(KeyboardInterrupt) as exc:
        record(1, "middle", minutes=5.0, seed=2, out=out, progress=False, parallel=False)
    partial = exc.value.args[0]
    assert partial.interrupted and partial.frames == 300
    df = load_log(out)
    assert df["frame"].max() < 300 and len(df) == partial.rows


@pytest.mark.parametrize("intersection", [1, 2])
def test_direction_classification_meets_98_percent(intersection):
    # 30 simulated minutes at mixed density give ~170-200 complete vehicle tracks. With n
    # tracks the bar is met when the observed accuracy is >= 0.98 and n >= 150: then at most
    # 3 errors, and the test can fail on a classifier that is a few percent worse.
    result = record(intersection, "mixed", minutes=30.0, seed=21, out=None, progress=False)
    acc = result.accuracy
    assert acc["tracks"] >= 150, acc
    assert acc["accuracy"] >= 0.98, acc


def test_cli_record_load_show(tmp_path):
    out = tmp_path / "cli.parquet"
    proc = subprocess.run([*LDT, "twin", "record", "--intersection", "1", "--minutes", "0.5", "--seed", "2",
                           "--out", str(out), "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["rows"] > 0 and info["frames"] == 300
    proc = subprocess.run([*LDT, "twin", "load", str(out), "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    png = tmp_path / "view.png"
    proc = subprocess.run([*LDT, "twin", "show", str(out), "--out", str(png)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert png.stat().st_size > 10_000


def test_cli_rejects_a_bad_log_in_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,frame,track_id,category,length,width,x,y,yaw,v,v_lon,v_lat,direction\n"
                   "0.0,0,1,car,4.5,1.8,1.0,2.0,90.0,5.0,5.0,0.0,straight\n")
    proc = subprocess.run([*LDT, "twin", "load", str(bad)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.startswith("ldt: error: ") and proc.stderr.count("\n") == 1
    assert "yaw" in proc.stderr and "degrees" in proc.stderr


def test_cli_loads_the_real_rsu_fixture():
    from pathlib import Path

    fixture = Path(__file__).parent / "fixtures" / "real_rsu_log.csv"
    proc = subprocess.run([*LDT, "twin", "load", str(fixture), "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["rows"] == 85


def test_parallel_recording_equals_in_process(tmp_path):
    record(2, "mixed", minutes=1.0, seed=9, out=tmp_path / "p.parquet", progress=False, parallel=True)
    record(2, "mixed", minutes=1.0, seed=9, out=tmp_path / "s.parquet", progress=False, parallel=False)
    pd.testing.assert_frame_equal(load_log(tmp_path / "p.parquet"), load_log(tmp_path / "s.parquet"))


def test_world_stream_stopped_early_leaves_nothing_behind(tmp_path, monkeypatch):
    import glob
    import tempfile

    from testbed.twin.stream import WorldStream

    # a temp folder of its own: other SUMO worlds on a shared host come and go in /tmp meanwhile
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    pattern = f"{tmp_path}/ldt-world-*"
    before = set(glob.glob(pattern))
    source = WorldStream(3000, intersection=1, density="low", seed=1, end_s=301)
    during: set[str] = set()
    for i, _ in enumerate(source):
        if i == 60:
            during = set(glob.glob(pattern)) - before
            break
    source.close()
    source.close()
    assert during, "the child's SUMO run folder was not where the test looks"
    assert source.proc.poll() is not None
    assert set(glob.glob(pattern)) <= before
