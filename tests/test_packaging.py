"""A non-editable install works from any directory (issue 16, hygiene).

The package is built from a copy of the working tree and installed, not editable, into a
fresh virtual environment (``--system-site-packages``, so torch, SUMO and zenoh come from
this machine; ``--no-deps --no-build-isolation``, so it is quick and offline). The copy is
deleted before anything runs, and every command runs from a folder that is neither the
checkout nor the venv: the shipped profiles, requirement tables, agents and twin networks
must come from the installed package. Before the fix (profiles/, kpi/, agents/ found only
beside the checkout) ``ldt link list`` printed no profile and ``ldt run`` found no scenario.

The same venv is the core install of issue 22: with ``LDT_TEST_HIDE`` set, a hook installed in it (a
``.pth`` file) makes every module of the extras (testbed/extras.py) unimportable, as if only
``pip install ldt-testbed`` had run; the links and the KPI check must work, and every command of an
extra must say in one line what to install.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "run-small"
HIDE = "LDT_TEST_HIDE"
# what the venv's .pth runs at every start: each finder of sys.meta_path wrapped so that it finds none of the
# hidden modules, as for a module not installed (``import torch``: "No module named 'torch'"; find_spec: None).
# sys.modules[name] = None is not the same: scipy looks a module up there and takes None for torch itself.
HOOK = f"""import os, sys
_HIDDEN = frozenset(filter(None, os.environ.get({HIDE!r}, "").split(",")))


class _Hiding:
    def __init__(self, finder):
        self._finder = finder

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _HIDDEN:
            return None
        find = getattr(self._finder, "find_spec", None)
        return None if find is None else find(name, path, target)

    def __getattr__(self, attr):
        return getattr(self._finder, attr)


if _HIDDEN:
    sys.meta_path[:] = [_Hiding(f) for f in sys.meta_path]
"""
# what `pip install .` does not read: keeping it out keeps the copy small and the build quick
SKIP = shutil.ignore_patterns(".git", "__pycache__", "*.pyc", "*.egg-info", "build", "dist", ".venv", "runs",
                              "reports", "tests", "docs", ".ruff_cache", ".pytest_cache", ".benchmarks")


def _env() -> dict[str, str]:
    """The caller's environment without anything that would put the checkout on sys.path (nor a folder of the
    caller's own profiles: the installed package's are what is tested)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "LDT_HOME")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


@pytest.fixture(scope="module")
def base() -> Iterator[Path]:
    """A folder of its own for the venv: pytest's numbered temporary folders are pruned by other
    pytest sessions on a shared machine, and a venv gone halfway reads as a packaging bug."""
    folder = Path(tempfile.mkdtemp(prefix="ldt-packaging-"))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def venv(base: Path) -> Path:
    src, env_dir = base / "src", base / "venv"
    shutil.copytree(ROOT, src, ignore=SKIP)
    # no pip of its own: the machine's pip (visible through --system-site-packages) installs into it
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(env_dir)],
                   check=True, env=_env(), timeout=60)
    python = env_dir / "bin" / "python"
    r = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                        "--no-index", "--disable-pip-version-check", str(src)],
                       cwd=base, env=_env(), capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, f"pip install . failed:\n{r.stdout}\n{r.stderr}"
    shutil.rmtree(src)  # nothing may lean on the sources it was built from
    site = env_dir / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    (site / "_ldt_test_hide.py").write_text(HOOK, encoding="utf-8")
    (site / "_ldt_test_hide.pth").write_text("import _ldt_test_hide\n", encoding="utf-8")
    return env_dir


@pytest.fixture()
def elsewhere(base: Path, request: pytest.FixtureRequest) -> Path:
    """A current directory with no profiles/, kpi/ or agents/ of its own."""
    folder = base / "elsewhere" / request.node.name
    folder.mkdir(parents=True)
    return folder


def _run(venv: Path, cwd: Path, *argv: str, timeout: float = 60, core: bool = False) -> subprocess.CompletedProcess:
    """``argv`` with the venv's programs; ``core``: as on a core install, every extra's module unimportable."""
    env = _env()
    if core:
        from testbed.extras import EXTRAS

        env[HIDE] = ",".join(sorted({m for modules in EXTRAS.values() for m, _ in modules}))
    return subprocess.run([str(venv / "bin" / argv[0]), *argv[1:]], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_the_venv_runs_its_own_copy(venv: Path, elsewhere: Path) -> None:
    code = ("import json, testbed, testbed.config as c; "
            "print(json.dumps({'file': testbed.__file__, 'data': str(c.data_root()), 'repo_root': str(c.REPO_ROOT)}))")
    r = _run(venv, elsewhere, "python", "-c", code)
    assert r.returncode == 0, r.stderr
    where = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("file", "data", "repo_root"):
        assert Path(where[key]).resolve().is_relative_to(venv.resolve()), (key, where[key])
        assert not Path(where[key]).resolve().is_relative_to(ROOT), (key, where[key])
    data = Path(where["data"])
    for shipped in ("profiles/links/wifi-5ghz.yaml", "profiles/links/traces/wifi-5ghz.trace",
                    "profiles/scenarios/default.yaml", "profiles/twin/intersection-1.yaml", "profiles/rl/reward.yaml",
                    "kpi/tr22886-ssms.yaml", "agents/intersection-1-right/manifest.json"):
        assert (data / shipped).is_file(), shipped
    assert (Path(where["file"]).parent / "twin" / "networks" / "intersection-1" / "build.netccfg").is_file()


def test_link_list_and_show_from_another_folder(venv: Path, elsewhere: Path) -> None:
    r = _run(venv, elsewhere, "ldt", "link", "list")
    assert r.returncode == 0, r.stderr
    for name in ("wifi-5ghz", "mmwave-60ghz", "cellular", "backhaul"):
        assert name in r.stdout, r.stdout
    r = _run(venv, elsewhere, "ldt", "link", "show", "wifi-5ghz")
    assert r.returncode == 0, r.stderr
    assert "wifi-5ghz" in r.stdout


def test_kpi_sets_and_a_user_path_from_another_folder(venv: Path, elsewhere: Path) -> None:
    """The shipped requirement tables are found; a relative path on the command line means the
    current directory's file, not one of the package's."""
    code = "from testbed.kpi.requirements import shipped_sets; print(len(shipped_sets()))"
    r = _run(venv, elsewhere, "python", "-c", code)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) >= 3
    (elsewhere / "mine.yaml").write_text("name: mine\nboth:\n  delay: {base_ms: 3.0}\n", encoding="utf-8")
    r = _run(venv, elsewhere, "ldt", "link", "show", "mine.yaml")
    assert r.returncode == 0, r.stderr
    assert "mine" in r.stdout
    r = _run(venv, elsewhere, "ldt", "link", "show", "profiles/links/wifi-5ghz.yaml")
    assert r.returncode != 0  # a path is the user's: it is not looked up among the shipped files
    assert "does not exist" in r.stderr


def test_a_short_run_from_another_folder(venv: Path, elsewhere: Path) -> None:
    """The default scenario, found among the installed files, staged and run by every node: 3 s of
    drive are enough (what is asserted is the status; the drive itself: tests/nodes/test_run.py)."""
    out = elsewhere / "run"
    r = _run(venv, elsewhere, "ldt", "run", "--duration", "3", "--out", str(out), "--no-progress", timeout=300)
    assert r.returncode == 0, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    meta = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert meta.get("status") == "completed", meta.get("status")
    # and its verdict, from the installed package's requirement tables (not the repository's)
    r = _run(venv, elsewhere, "ldt", "kpi", "check", str(out))
    assert r.returncode in (0, 1, 3), f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    assert re.search(r"\d+ pass, \d+ fail", r.stdout) and not re.search(r"\b0 pass, 0 fail", r.stdout), r.stdout


def test_the_core_install_runs_links_kpi_and_reports(venv: Path, elsewhere: Path) -> None:
    """`ldt report` itself takes ~10 s on this host: that its module imports without the extras is enough here
    (what it renders: tests/kpi)."""
    r = _run(venv, elsewhere, "python", "-c", "import testbed.kpi.report, testbed.api; import torch", core=True)
    assert r.returncode == 1 and "No module named 'torch'" in r.stderr, r.stderr  # the hook hides torch, only
    r = _run(venv, elsewhere, "ldt", "link", "list", core=True)
    assert r.returncode == 0, r.stderr
    assert "wifi-5ghz" in r.stdout
    r = _run(venv, elsewhere, "ldt", "kpi", "check", str(FIXTURE), core=True)
    assert r.returncode in (0, 1), r.stderr  # 1: a KPI of the fixture fails, which is a verdict, not an error
    assert re.search(r"\d+ pass, \d+ fail", r.stdout) and not re.search(r"\b0 pass, 0 fail", r.stdout), r.stdout
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(("argv", "extra"), [
    (("run", "--duration", "3", "--out", "OUT", "--no-progress"), "run"),
    (("agents", "show", "agents/intersection-1-right"), "agents"),
    (("twin", "record", "--intersection", "1", "--out", "OUT/log.parquet"), "twin"),
])
def test_a_command_of_a_missing_extra_says_what_to_install(venv: Path, elsewhere: Path, argv: tuple,
                                                           extra: str) -> None:
    out = elsewhere / "out"
    r = _run(venv, elsewhere, "ldt", *(a.replace("OUT", str(out)) for a in argv), core=True)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.rstrip().endswith(f"pip install 'ldt-testbed[{extra}]'"), r.stderr
    assert not out.exists()
