"""The ``ldt`` command: help everywhere, one-line errors, and real runs of ``ldt link``."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from testbed.cli import main

LDT = [sys.executable, "-m", "testbed.cli"]


def run_ldt(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*LDT, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args", [[], ["link"], ["link", "run"], ["link", "bench"], ["link", "list"], ["link", "show"],
                                  ["link", "ctl"]])
def test_every_command_has_help(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*args, "--help"])
    assert exc.value.code == 0
    assert "usage: ldt" in capsys.readouterr().out


def test_top_level_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "link" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, expected",
    [
        (["link", "run", "--profile", "no-such", "--udp", "127.0.0.1:0=127.0.0.1:9"], "no such link profile; known: "),
        (["link", "run", "--profile", "example", "--udp", "127.0.0.1:0"], "expected LISTEN=TARGET"),
        (["link", "run", "--profile", "example", "--udp", "127.0.0.1:x=127.0.0.1:9"], "is not a number"),
        (["link", "run", "--profile", "example", "--udp", "127.0.0.1:70000=127.0.0.1:9"], "allowed: 0-65535"),
        (["link", "run", "--profile", "example"], "needs at least one relay"),
        (["link", "run", "--profile", "example", "--udp", "127.0.0.1:0=127.0.0.1:9", "--log", "x.txt"], ".parquet"),
        (["link", "run", "--profile", "example", "--udp", "127.0.0.1:0=127.0.0.1:9", "--duration", "-1"], "--duration"),
        (["link", "bench", "--only", "nope"], "unknown check; allowed: delay"),
        (["link", "show", "profiles/links/missing.yaml"], "profile file does not exist"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, expected, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("ldt: error: ")
    assert expected in err
    assert err.count("\n") == 1, err


def test_bad_profile_names_file_and_key(tmp_path, capsys):
    bad = tmp_path / "typo.yaml"
    bad.write_text("name: typo\nboth:\n  delay: {base_ms: 5, jiter_ms: 1}\n")
    assert main(["link", "show", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "both.delay.jiter_ms" in err and "allowed here" in err


def test_usage_error_is_one_line():
    proc = run_ldt("link", "run", "--profile", "example", "--nope")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "unrecognized arguments" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_list_and_show(capsys):
    assert main(["link", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("wifi-5ghz", "mmwave-60ghz", "cellular", "backhaul", "example"):
        assert name in out
    assert main(["link", "show", "wifi-5ghz"]) == 0
    out = capsys.readouterr().out
    assert "paretonormal" in out and "trace" in out and "source paper" in out


def test_link_run_for_a_duration_prints_counters(tmp_path):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    host, port = receiver.getsockname()
    target = f"{host}:{port}"
    log = tmp_path / "pkts.csv"
    pcap = tmp_path / "pkts.pcap"
    proc = subprocess.Popen(
        [*LDT, "link", "run", "--profile", "example", "--udp", f"127.0.0.1:0={target}", "--duration", "1.5",
         "--json", "--log", str(log), "--pcap", str(pcap), "--seed", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    ready = proc.stdout.readline()
    assert ready.startswith("ldt link: ready profile=example seed=4 udp=127.0.0.1:")
    listen = ready.split("udp=")[1].split("->")[0]
    host, port = listen.rsplit(":", 1)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(50):
        sender.sendto(b"%d" % i, (host, int(port)))
    out, err = proc.communicate(timeout=30)
    sender.close()
    receiver.close()
    assert proc.returncode == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    up = result["counters"]["up"]
    assert up["delivered"]["packets"] + up["lost"]["packets"] == 50
    assert log.read_text().count("\n") == 51  # header + one row per datagram
    assert pcap.stat().st_size > 24


def test_link_run_stops_cleanly_on_ctrl_c():
    proc = subprocess.Popen(
        [*LDT, "link", "run", "--profile", "wifi-5ghz", "--udp", "127.0.0.1:0=127.0.0.1:9",
         "--tcp", "127.0.0.1:0=127.0.0.1:9"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    ready = proc.stdout.readline()
    assert "ready" in ready
    tcp_port = int(ready.split("tcp=")[1].split("->")[0].rsplit(":", 1)[1])
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "kernel socket drops" in out
    assert "Traceback" not in err
    # the port is free again: nothing of the relay survived
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", tcp_port))
    s.close()


def test_link_run_sigterm_also_stops_it():
    proc = subprocess.Popen([*LDT, "link", "run", "--profile", "example", "--udp", "127.0.0.1:0=127.0.0.1:9"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "ready" in proc.stdout.readline()
    t0 = time.monotonic()
    proc.terminate()
    proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert time.monotonic() - t0 < 10


def test_sigusr1_prints_every_threads_stack_and_the_command_goes_on():
    proc = subprocess.Popen([*LDT, "link", "run", "--profile", "example", "--udp", "127.0.0.1:0=127.0.0.1:9"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "ready" in proc.stdout.readline()
    proc.send_signal(signal.SIGUSR1)
    time.sleep(0.5)  # deliberate: time for a wrong handler to have stopped the command; nothing to wait on
    assert proc.poll() is None  # a stack dump, not a stop
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert "Current thread" in err and "testbed/cli.py" in err


# ----------------------------------------------------------------------------- ldt run: one line, not a traceback

RUN_SCENARIO = {"name": "cli", "seed": 3, "duration_s": 30.0, "warmup_s": 5.0,
                "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
                "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0}],
                "cp": {"probe_seconds": 0.0}}


def _scenario(tmp_path, **over) -> str:
    import yaml

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(RUN_SCENARIO | over), encoding="utf-8")
    return str(path)


def run_here(capsys: pytest.CaptureFixture, *args: str) -> subprocess.CompletedProcess:
    """``ldt`` run in this process (``main``, as ``sys.exit(main())`` runs it), with what it printed:
    an error that stops ``ldt run`` before any node starts costs no interpreter start and imports."""
    capsys.readouterr()
    code = main(list(args))
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["ldt", *args], code, out.out, out.err)


def _one_line_error(proc: subprocess.CompletedProcess, code: int, *expected: str) -> None:
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("ldt: error: ")]
    assert len(lines) == 1, proc.stderr
    for text in expected:
        assert text in lines[0], lines[0]


@pytest.fixture
def tiny_mount(tmp_path):
    """A tmpfs of 64 KiB (``ro``: read-only) at tmp_path/mnt; needs root, unmounted afterwards."""
    made = []

    def mount(options: str):
        mnt = tmp_path / f"mnt{len(made)}"
        mnt.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size=64k,{options}", "tmpfs", str(mnt)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
        made.append(mnt)
        return mnt

    yield mount
    for mnt in made:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_run_out_is_a_file_is_one_line(tmp_path, capsys):
    out = tmp_path / "a-file"
    out.write_text("x")
    proc = run_here(capsys, "run", _scenario(tmp_path), "--out", str(out), "--no-progress")
    _one_line_error(proc, 2, str(out), "is a file")
    proc = run_here(capsys, "run", _scenario(tmp_path), "--out", str(out / "run"), "--no-progress")
    _one_line_error(proc, 2, "is a file")


def test_run_in_a_read_only_folder_is_one_line(tmp_path, tiny_mount, capsys):
    ro = tiny_mount("ro")
    proc = run_here(capsys, "run", _scenario(tmp_path), "--out", str(ro / "run"), "--no-progress")
    _one_line_error(proc, 2, str(ro / "run"), "Read-only file system")


def test_run_on_a_full_disk_is_one_line_and_the_run_says_failed(tmp_path, tiny_mount, capsys):
    full = tiny_mount("rw")  # 64 KiB: run.json and plan.json fit, the signed bundles do not
    proc = run_here(capsys, "run", _scenario(tmp_path), "--out", str(full / "run"), "--no-progress")
    _one_line_error(proc, 1, "No space left on device")
    meta = json.loads((full / "run" / "run.json").read_text())
    assert meta["status"] == "failed" and "No space left on device" in meta["error"]


def test_run_with_a_missing_trust_key_is_one_line_and_makes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    proc = run_here(capsys, "run", _scenario(tmp_path, security={"trust_key": str(tmp_path / "nope.pub")}),
                    "--out", str(out), "--no-progress")
    _one_line_error(proc, 2, "security.trust_key", "nope.pub", "does not exist")
    assert not out.exists()


def test_a_ctrl_c_inside_an_extensions_import_is_an_interrupt(monkeypatch, capsys):
    """SIGINT during scipy's C-extension import surfaces as an ImportError caused by KeyboardInterrupt;
    `ldt` once let it out as a traceback and exit 1 instead of 130 (seen in the SIGINT test below)."""
    import argparse

    import testbed.cli as cli

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise ImportError("scipy.special._ufuncs") from e

    def broken_import(args):
        raise ImportError("no module named nothing")

    for handler, expected in ((interrupted_import, 130), (broken_import, None)):
        parser = argparse.ArgumentParser()
        parser.set_defaults(handler=handler)
        monkeypatch.setattr(cli, "build_parser", lambda p=parser: p)
        if expected is None:
            with pytest.raises(ImportError, match="no module named nothing"):
                cli.main([])
        else:
            assert cli.main([]) == expected
            assert "ldt: interrupted" in capsys.readouterr().err


@pytest.mark.parametrize("after_s", [0.5, 2.0])
def test_a_sigint_at_any_moment_stops_a_run_started_with_sigint_ignored(tmp_path, after_s):
    """A script's background job has SIGINT ignored; ``ldt run`` must hear it from its first instant
    (it sat through it for ~4 s, the imports and the staging, and then ran the whole scenario)."""
    out = tmp_path / "run"
    proc = subprocess.Popen([*LDT, "run", _scenario(tmp_path, duration_s=60.0), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        time.sleep(after_s)  # the moment of the stimulus, not a wait for something
        os.kill(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    if out.exists():  # stopped once the run folder existed: it says so, and holds no private key
        assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
        for p in out.rglob("*"):
            assert not p.is_file() or b"PRIVATE KEY" not in p.read_bytes(), p
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert left == []


def test_an_unknown_option_names_the_subcommand_and_the_nearest_option(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--duraton=40"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err == ("ldt run: error: unrecognized arguments: --duraton=40; did you mean --duration? "
                   "(see ldt run --help)\n")
    with pytest.raises(SystemExit):
        main(["link", "bench", "--quick", "--zzz"])
    assert capsys.readouterr().err == \
        "ldt link bench: error: unrecognized arguments: --zzz (see ldt link bench --help)\n"


def test_kpi_only_names_the_set_as_typed_not_a_python_list():
    from testbed.errors import UserError
    from testbed.kpi.commands import requirement_sets

    with pytest.raises(UserError) as exc:
        requirement_sets([], ["tr22886x"])
    assert str(exc.value).startswith("--only tr22886x: no such set; known: ") and "[" not in str(exc.value)


def test_twin_show_refuses_a_missing_output_folder_and_makes_none(tmp_path, capsys):
    import pandas as pd

    from testbed.errors import UserError
    from testbed.twin.show import render_top_view

    log = tmp_path / "log.csv"
    log.write_text("t\n")
    assert main(["twin", "show", str(log), "--out", str(tmp_path / "nope" / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "folder" in err and "does not exist" in err
    with pytest.raises(UserError, match="does not exist"):
        columns = ["t", "frame", "track_id", "category", "x", "y", "yaw", "length", "width"]
        render_top_view(pd.DataFrame(columns=columns), tmp_path / "nope" / "y.png")
    assert not (tmp_path / "nope").exists()


def test_a_piped_table_keeps_its_headers_whole(capsys, monkeypatch):
    from testbed.net.commands import print_counters
    from testbed.net.link import FATE_NAMES

    monkeypatch.delenv("COLUMNS", raising=False)  # a pipe with no $COLUMNS (pytest-xdist's workers set 80)

    cell = {"packets": 123456, "bytes": 987654321}
    print_counters("wifi-5ghz", {d: {f: cell for f in FATE_NAMES} for d in ("down", "up")}, 1.0)
    out = capsys.readouterr().out  # captured: not a terminal
    header = next(line for line in out.splitlines() if "direction" in line)
    assert "…" not in out
    for fate in FATE_NAMES:
        assert fate in header
    assert out.count("123456 pkt / 987654321 B") == 2 * len(FATE_NAMES)


def test_agents_commands_find_the_shipped_bundles_from_any_folder(tmp_path, monkeypatch):
    from testbed.config import DataNotFound, data_path
    from testbed.rl.commands import agent_path

    monkeypatch.chdir(tmp_path)  # no ./agents here
    monkeypatch.delenv("LDT_HOME", raising=False)
    shipped = data_path("agents", "intersection-1-right")
    assert agent_path("agents/intersection-1-right") == shipped
    assert agent_path("intersection-1-right") == shipped
    with pytest.raises(DataNotFound, match=r"agent bundle 'agents/nope' does not exist; looked in .*nope"):
        agent_path("nope")
    (tmp_path / "mine").mkdir()
    assert agent_path("mine") == tmp_path / "mine"  # the user's own folder first
