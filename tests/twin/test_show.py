"""The top view renders a readable PNG, with and without a SUMO network."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from testbed.errors import UserError
from testbed.twin.schema import load_log, normalize_log
from testbed.twin.show import busiest_window, render_top_view

from .test_schema import FIXTURE, make_log

NODES = """<nodes>
  <node id="C" x="0" y="0" type="traffic_light"/>
  <node id="N" x="0" y="60"/> <node id="S" x="0" y="-60"/>
  <node id="E" x="60" y="0"/> <node id="W" x="-60" y="0"/>
</nodes>
"""
EDGES = """<edges>
  <edge id="WC" from="W" to="C" numLanes="2" speed="13"/> <edge id="CW" from="C" to="W" numLanes="2" speed="13"/>
  <edge id="EC" from="E" to="C" numLanes="2" speed="13"/> <edge id="CE" from="C" to="E" numLanes="2" speed="13"/>
  <edge id="NC" from="N" to="C" numLanes="1" speed="13"/> <edge id="CN" from="C" to="N" numLanes="1" speed="13"/>
  <edge id="SC" from="S" to="C" numLanes="1" speed="13"/> <edge id="CS" from="C" to="S" numLanes="1" speed="13"/>
</edges>
"""


@pytest.fixture(scope="module")
def tiny_net(tmp_path_factory) -> Path:
    exe = shutil.which("netconvert")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("netconvert is not on PATH (install eclipse-sumo)")
        pytest.skip("netconvert is not on PATH")
    d = tmp_path_factory.mktemp("net")
    (d / "x.nod.xml").write_text(NODES)
    (d / "x.edg.xml").write_text(EDGES)
    out = d / "x.net.xml"
    # keep the network's own coordinates: the junction C, where the RSU stands, is (0, 0)
    subprocess.run([exe, "--node-files", str(d / "x.nod.xml"), "--edge-files", str(d / "x.edg.xml"),
                    "--sidewalks.guess", "--no-turnarounds", "--offset.disable-normalization",
                    "-o", str(out)], check=True, capture_output=True, timeout=60)
    return out


def assert_reads_as_picture(path: Path) -> np.ndarray:
    assert path.exists() and path.stat().st_size > 10_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 400
    rgb = (img[..., :3] * 255).astype(np.int64)
    packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    assert len(np.unique(packed)) > 20, "the picture is (nearly) one colour"
    assert rgb.std() > 5.0
    return img


def test_render_without_network(tmp_path):
    df = load_log(FIXTURE)
    out = render_top_view(df, tmp_path / "plain.png", sensor_range_m=30.0)
    assert out == tmp_path / "plain.png"
    assert_reads_as_picture(out)


def test_render_with_network(tmp_path, tiny_net):
    df = load_log(FIXTURE)
    with_net = assert_reads_as_picture(render_top_view(df, tmp_path / "net.png", net_path=tiny_net,
                                                       rsu_xy=(0.0, 0.0), sensor_range_m=30.0))
    without = mpimg.imread(render_top_view(df, tmp_path / "plain.png", sensor_range_m=30.0))
    assert with_net.shape == without.shape and not np.allclose(with_net, without)


def test_rsu_offset_shifts_the_network(tmp_path, tiny_net):
    df = load_log(FIXTURE)
    a = mpimg.imread(render_top_view(df, tmp_path / "a.png", net_path=tiny_net, sensor_range_m=30.0))
    b = mpimg.imread(render_top_view(df, tmp_path / "b.png", net_path=tiny_net, rsu_xy=(20.0, 0.0),
                                     sensor_range_m=30.0))
    assert not np.allclose(a, b)


def test_busiest_window_and_empty_log(tmp_path):
    df = normalize_log(make_log())  # 3 objects in frames 0-4, 2 after
    assert busiest_window(df, 0.5) == 0.0
    late = df.assign(t=lambda d: d["t"] + 10.0)
    assert busiest_window(late, 0.3) == pytest.approx(10.0)
    assert_reads_as_picture(render_top_view(df.iloc[:0], tmp_path / "empty.png", sensor_range_m=20.0))


def test_render_options_and_errors(tmp_path):
    df = normalize_log(make_log())
    assert_reads_as_picture(render_top_view(df, tmp_path / "t.png", t_start=0.2, seconds=0.5, trails=False))
    with pytest.raises(UserError, match="lacks column"):
        render_top_view(df.drop(columns=["yaw"]), tmp_path / "x.png")
    with pytest.raises(UserError, match="no such SUMO network"):
        render_top_view(df, tmp_path / "x.png", net_path=tmp_path / "missing.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge")
    with pytest.raises(UserError, match="cannot read as a SUMO network"):
        render_top_view(df, tmp_path / "x.png", net_path=bad)
    assert math.isfinite(busiest_window(df, 3.0))
