"""The executor abstraction without a cluster: how a remote task's results land, refused folders, options."""

from __future__ import annotations

import io
import json
import sys
import tarfile
import threading
import time
from pathlib import Path

import pytest

from testbed.cli import main
from testbed.drive import experiment as E
from testbed.errors import UserError
from testbed.executors import LocalExecutor, Task, pack_folder, unpack_folder


def _tar(members: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def _file(name: str, data: bytes = b"x") -> tuple[tarfile.TarInfo, bytes]:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    return info, data


def test_a_packed_folder_comes_back_whole(tmp_path):
    src = tmp_path / "src"
    (src / "tables").mkdir(parents=True)
    (src / "run.json").write_text('{"status": "completed"}')
    (src / "tables" / "passes.parquet").write_bytes(b"\0" * 1000)
    dest = unpack_folder(pack_folder(src), tmp_path / "dest")
    assert sorted(str(p.relative_to(dest)) for p in dest.rglob("*")) == ["run.json", "tables",
                                                                        "tables/passes.parquet"]
    assert (dest / "tables" / "passes.parquet").read_bytes() == b"\0" * 1000


@pytest.mark.parametrize("evil", ["../outside.txt", "/tmp/absolute.txt", "a/../../outside.txt"])
def test_a_folder_naming_a_path_outside_is_refused(tmp_path, evil):
    """A remote task's folder is data from another host: a member escaping the destination is refused."""
    dest = tmp_path / "d" / "run"
    with pytest.raises(UserError, match="could not be unpacked"):
        unpack_folder(_tar([_file("ok.txt"), _file(evil)]), dest)
    assert not (tmp_path / "d" / "outside.txt").exists() and not (tmp_path / "outside.txt").exists()


def test_a_link_out_of_the_folder_is_refused(tmp_path):
    link = tarfile.TarInfo("passwd")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    with pytest.raises(UserError, match="could not be unpacked"):
        unpack_folder(_tar([(link, None)]), tmp_path / "run")
    assert not (tmp_path / "run" / "passwd").is_symlink()


def _row(agent: str, run: int, **kw) -> dict:
    return {"agent": agent, "train_seed": -1, "run": run, "route": 1, "density": "low", **kw}


def test_rows_of_a_test_run_twice_count_once(tmp_path):
    """A retried Ray task (or a matrix finished by the other executor) hands back rows the cell has: each
    test stays in the cell's file once; a row cut by an interrupt does not glue to the next."""
    path = tmp_path / "route-1-low.jsonl"
    path.write_text(json.dumps(_row("conventional", 0)) + "\n" + '{"agent": "conv')  # cut mid-row
    assert E._append_rows(path, [_row("conventional", 0, x=2), _row("conventional", 1)]) == 1
    assert E._append_rows(path, [_row("conventional", 1), _row("local1", 0), _row("local1", 0)]) == 1
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            assert line == '{"agent": "conv'  # the cut row, on a line of its own

    assert [(r["agent"], r["run"]) for r in rows] == [("conventional", 0), ("conventional", 1), ("local1", 0)]
    assert "x" not in rows[0]  # the first row of a test is kept


def _networked_task(name: str = "route-1-low-conventional-0") -> Task:
    return Task(name, E.remote_networked_test, (1, "low", "conventional", 0, {}, None, 0, -1), num_cpus=2)


def test_a_remote_run_folder_lands_in_out_runs_and_the_row_names_it(tmp_path):
    out = tmp_path / "m"
    (out / "cells").mkdir(parents=True)
    old = out / "runs" / "route-1-low-conventional-0"
    old.mkdir(parents=True)
    (old / "run.json").write_text('{"status": "interrupted"}')  # left by an interrupted call
    src = tmp_path / "worker" / "route-1-low-conventional-0"
    src.mkdir(parents=True)
    (src / "run.json").write_text('{"status": "completed"}')
    failed: list[str] = []
    E._land_networked(out, _networked_task(), {"row": _row("conventional", 0, run_dir=str(src)), "failure": None,
                                               "folder": pack_folder(src)}, failed)
    (row,) = [json.loads(ln) for ln in (out / "cells" / "route-1-low.jsonl").read_text().splitlines()]
    assert row["run_dir"] == str(old) and json.loads((old / "run.json").read_text())["status"] == "completed"
    kept = [p.name for p in (out / "runs").iterdir() if p.name != old.name]
    assert len(kept) == 1 and kept[0].startswith("route-1-low-conventional-0.interrupted-") and not failed


def test_a_run_folder_on_shared_storage_stays_there_and_a_failure_is_logged(tmp_path):
    out = tmp_path / "m"
    (out / "cells").mkdir(parents=True)
    on_storage = tmp_path / "storage" / "runs" / "route-1-low-conventional-0"
    failed: list[str] = []
    E._land_networked(out, _networked_task(), {"row": _row("conventional", 0, run_dir=str(on_storage)),
                                               "failure": None, "folder": None}, failed)
    (row,) = [json.loads(ln) for ln in (out / "cells" / "route-1-low.jsonl").read_text().splitlines()]
    assert row["run_dir"] == str(on_storage) and not (out / "runs").exists()
    E._land_networked(out, _networked_task("route-1-low-conventional-1"),
                      {"row": None, "failure": {"agent": "conventional", "run": 1, "error": "the run failed: x",
                                                "run_dir": "/elsewhere"}, "folder": None}, failed)
    assert failed == ["route-1-low-conventional-1: the run failed: x"]
    (f,) = [json.loads(ln) for ln in (out / "cells" / "route-1-low.failed.jsonl").read_text().splitlines()]
    assert f["run"] == 1 and f["run_dir"] == "/elsewhere"


def test_a_stop_tells_the_running_tasks_and_starts_no_queued_one():
    """The local pool's stop: ``abort`` is called (the running tasks watch it), queued tasks never start."""
    stop, started = threading.Event(), []

    def task(i: int) -> int:
        started.append(i)
        if i:
            stop.wait(10)
        return i

    def on_result(t: Task, v: int) -> None:
        raise KeyboardInterrupt  # Ctrl-C while the first result is handled

    ex = LocalExecutor(2, pool="thread", abort=stop.set, poll_s=0.01)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        ex.run([Task(str(i), task, (i,)) for i in range(6)], on_result)
    # the stop cancelled what was queued then: 0 had ended, 1 and 2 at most had started (each waits for the
    # stop), so neither worker was free to start 3, 4 or 5 before the cancel
    assert time.monotonic() - t0 < 5 and 0 in started and set(started) <= {0, 1, 2}


def test_inline_tasks_report_errors_or_raise_them():
    got, errs = [], []
    LocalExecutor(1, pool="inline").run([Task("a", int, ("1",)), Task("b", int, ("x",)), Task("c", int, ("3",))],
                                        lambda t, v: got.append(v), on_error=lambda t, e: errs.append(t.key))
    assert got == [1, 3] and errs == ["b"]
    with pytest.raises(ValueError):
        LocalExecutor(1, pool="inline").run([Task("b", int, ("x",))], lambda t, v: None)


@pytest.mark.parametrize("pool", ["inline", "thread"])
def test_each_value_of_a_stream_task_is_a_result(pool):
    """A stream task (a fast cell on Ray yields its rows one by one) gives one result per value here too."""
    got = []
    LocalExecutor(2, pool=pool).run([Task("s", range, (3,), stream=True), Task("p", int, ("7",))],
                                    lambda t, v: got.append((t.key, v)))
    assert sorted(got) == [("p", 7), ("s", 0), ("s", 1), ("s", 2)]


def test_ray_options_are_checked_before_anything_is_written(tmp_path):
    spec = E.MatrixSpec(routes=(1,), densities=("low",), agents=("conventional",), runs=1, mode="fast")
    for kw, what in ((dict(executor="ray", workers=2), "--workers applies to the local executor"),
                     (dict(address="auto"), "apply to --executor ray only"),
                     (dict(executor="ray", storage=str(tmp_path / "s")), "--storage applies to the networked"),
                     (dict(executor="ray", cpus_per_test=2.0), "--cpus-per-test"),
                     (dict(executor="dask"), "--executor 'dask'")):
        with pytest.raises(UserError, match=what):
            E.run_matrix(spec, tmp_path / "m", progress=False, **kw)
    assert not (tmp_path / "m").exists()


def test_without_ray_the_ray_executor_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    """``ray`` not installed (as the interpreter sees a missing module): one line, exit 2, nothing written."""
    monkeypatch.setitem(sys.modules, "ray", None)
    out = tmp_path / "m"
    assert main(["experiment", "hil", "--mode", "fast", "--quick", "--executor", "ray", "--out", str(out),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == "ldt: error: --executor ray needs the 'cluster' extra (ray not installed): " \
                  "pip install 'ldt-testbed[cluster]'"
    assert main(["agents", "sweep", str(tmp_path / "none.npz"), "--executor", "ray", "--out", str(tmp_path / "s"),
                 "--json"]) == 2
    assert "needs the 'cluster' extra" in capsys.readouterr().err and not out.exists()
    assert not Path(tmp_path / "s" / "raw").exists()
