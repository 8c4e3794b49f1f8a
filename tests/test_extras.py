"""The install in parts (issue 22): a core without torch or SUMO, extras, and one line when one is missing.

A module is made "not installed" as the interpreter itself knows it: ``sys.modules[name] = None``
makes ``import name`` fail with ModuleNotFoundError and ``importlib.util.find_spec`` answer None,
exactly as for a module that is absent. The fresh venv of a core install is tests/test_packaging.py's.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from testbed import extras
from testbed.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
HEAVY = ("torch", "eclipse-sumo", "libsumo", "sumolib", "traci", "numba", "safetensors", "eclipse-zenoh", "tuf",
         "d3rlpy", "cryptography")


def _name(requirement: str) -> str:
    return re.match(r"[A-Za-z0-9._-]+", requirement).group(0).lower()


def _resolved(extra: str) -> set[str]:
    """The distributions an extra installs, its ``ldt-testbed[...]`` references followed."""
    out: set[str] = set()
    for req in PYPROJECT["optional-dependencies"][extra]:
        if _name(req) == extras.DIST:
            for inner in re.search(r"\[(.*)\]", req).group(1).split(","):
                out |= _resolved(inner.strip())
        else:
            out.add(_name(req))
    return out


def test_the_core_needs_neither_torch_nor_sumo() -> None:
    core = {_name(r) for r in PYPROJECT["dependencies"]}
    assert not core & set(HEAVY), core & set(HEAVY)
    assert {"numpy", "pandas", "pyarrow", "pyyaml", "scipy", "matplotlib", "rich", "scapy"} <= core


def test_the_checked_modules_are_the_extras_of_pyproject() -> None:
    """testbed/extras.py checks, for each extra, a module of every distribution pyproject.toml gives it:
    an extra gaining a dependency without a check would give a traceback instead of the one line."""
    for extra, modules in extras.EXTRAS.items():
        dists = {dist for _, dist in modules}
        if extra == "dev":
            assert dists <= _resolved("dev")
        else:
            assert dists == _resolved(extra), extra
    assert _resolved("all") == _resolved("twin") | _resolved("agents") | _resolved("run") | _resolved("cluster")
    assert "torch==2.13.0" in PYPROJECT["optional-dependencies"]["agents"]  # the CPU build on this disk
    assert _resolved("cluster") == {"ray"}  # --executor ray (testbed/executors.py)
    assert 'pip install --quiet -e ".[all,dev]"' in (ROOT / "install.sh").read_text(encoding="utf-8")


@pytest.mark.parametrize(("argv", "extra"), [
    (["link", "list"], None), (["link", "show", "wifi-5ghz"], None), (["kpi", "check", "RUN"], None),
    (["kpi", "list"], None), (["report", "RUN"], None), (["twin", "load", "x.parquet"], None),
    (["twin", "record", "--intersection", "1", "--out", "x.parquet"], "twin"),
    (["agents", "show", "agents/intersection-1-right"], "agents"),
    (["run"], "run"), (["experiment", "poc"], "run"),
])
def test_each_command_declares_its_extra(argv: list[str], extra: str | None) -> None:
    assert getattr(build_parser().parse_args(argv), "extra", None) == extra


def test_a_missing_extra_is_one_line_before_the_command_starts(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "zenoh", None)
    out = tmp_path / "run"
    assert main(["run", "--duration", "3", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == "ldt: error: ldt run needs the 'run' extra (zenoh not installed): pip install 'ldt-testbed[run]'\n"
    assert not out.exists()  # refused before anything was made

    monkeypatch.setitem(sys.modules, "torch", None)
    assert main(["agents", "show", "agents/intersection-1-right"]) == 2
    err = capsys.readouterr().err
    assert "ldt agents show needs the 'agents' extra (torch not installed): pip install 'ldt-testbed[agents]'" in err
    assert extras.missing("twin") == [] and extras.missing("run") == ["torch", "zenoh"]


def test_an_undeclared_import_of_an_extra_reads_the_same(monkeypatch, capsys) -> None:
    """A command that imports an extra's module without declaring it (d3rlpy: `ldt agents bench`) still gives
    the one line; a core module missing is a broken install and keeps its traceback."""
    import argparse

    import testbed.cli as cli

    def needs(module: str):
        def handler(args):
            raise ModuleNotFoundError(f"No module named {module!r}", name=module)
        return handler

    for module, expected in (("d3rlpy.algos", "'dev' extra (d3rlpy not installed): pip install 'ldt-testbed[dev]'"),
                             ("torch.nn", "'agents' extra (torch not installed)"), ("yaml", None)):
        parser = argparse.ArgumentParser()
        parser.set_defaults(handler=needs(module))
        monkeypatch.setattr(cli, "build_parser", lambda p=parser: p)
        if expected is None:
            with pytest.raises(ModuleNotFoundError):
                cli.main([])
        else:
            assert cli.main([]) == 2
            assert expected in capsys.readouterr().err


def test_the_parser_builds_without_any_extra() -> None:
    """Every command's --help works on a core install: building the parser imports no extra."""
    hidden = sorted({m for modules in extras.EXTRAS.values() for m, _ in modules})
    code = (f"import sys\nfor m in {hidden!r}: sys.modules[m] = None\n"
            "from testbed.cli import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pandas', 'matplotlib', 'testbed.api')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr  # before the fix too; what would break it is an extra's import at the top
    assert r.stdout.strip() == "[]"  # nor the core's heaviest libraries: --help stays quick


def test_a_core_install_is_told_the_first_three_missing_modules(monkeypatch) -> None:
    for module, _ in extras.EXTRAS["run"]:
        monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(extras.MissingExtra) as info:
        extras.require("run", "ldt run")
    more = len(extras.EXTRAS["run"]) - 3
    assert str(info.value) == ("ldt run needs the 'run' extra (libsumo, traci, sumolib and "
                               f"{more} more not installed): pip install 'ldt-testbed[run]'")
    extras.require(None, "ldt link list")  # a core command needs nothing
