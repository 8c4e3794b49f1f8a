"""``ldt report``: a self-contained page that renders in headless Chromium with every image and no error."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from testbed.cli import main

RUN = Path(__file__).parents[1] / "fixtures" / "run-small"
ARTEFACTS = Path(os.environ.get("LDT_TEST_ARTEFACTS", Path(__file__).parents[2] / "reports" / "test-artefacts"))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["report", str(RUN), "--out", str(out)]) == 0
    return out


def test_report_files_and_tables(report):
    page = (report / "index.html").read_text(encoding="utf-8")
    for name in ("verdicts", "consistency", "cp_rx", "cp_tx", "downloads", "download_chunks", "cav_state"):
        assert (report / f"{name}.csv").is_file(), name
    verdicts = pd.read_csv(report / "verdicts.csv")
    assert {"verdict", "reason", "measured_p99", "paper"} <= set(verdicts.columns)
    assert len(verdicts) == len(re.findall(r"<tr class='(pass|fail|nm)'>", page))
    # self-contained: every image is a data URI, nothing is fetched from elsewhere
    srcs = re.findall(r"src=[\"']([^\"']+)", page)
    assert len(srcs) >= 5 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "http://" not in page and "https://" not in page


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed (./install.sh)")
def test_report_renders_in_headless_chromium(report):
    url = (report / "index.html").as_uri()
    args = ["chromium", "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000"]
    dom = subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
    assert int(attrs["images"]) >= 5
    assert attrs["images-loaded"] == attrs["images"], attrs
    assert attrs["errors"] == "0", attrs.get("error-text")
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTEFACTS / "report.png"
    subprocess.run([*args, "--hide-scrollbars", "--window-size=1200,2400", f"--screenshot={shot}", url],
                   capture_output=True, timeout=120)
    assert shot.stat().st_size > 50_000


def test_report_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["report", str(RUN), "--out", str(tmp_path / "r"), "--experiment", str(tmp_path)]) == 2
