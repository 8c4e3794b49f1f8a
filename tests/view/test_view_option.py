"""``ldt run --view [PORT]``: the port is checked, and a taken one named, before any run folder is made."""

from __future__ import annotations

import socket

import pytest

from testbed.cli import main
from testbed.errors import UserError
from testbed.nodes.commands import VIEW_PORT, view_port


def test_the_port_is_checked_before_the_run(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["run", "--view", "80", "--out", str(out), "--no-progress"]) == 2
    assert "--view 80: allowed 1024-65535" in capsys.readouterr().err
    assert not out.exists()
    for bad in ("x", "70000"):
        with pytest.raises(UserError, match="--view"):
            view_port(bad)
    assert VIEW_PORT == 8765


def test_a_taken_port_is_named_before_the_run(tmp_path, capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        if taken < 1024:
            pytest.skip("the kernel gave a privileged port")
        out = tmp_path / "run"
        assert main(["run", "--view", str(taken), "--out", str(out), "--no-progress"]) == 2
        assert f"--view {taken}: 127.0.0.1:{taken} is taken" in capsys.readouterr().err
        assert not out.exists()
