"""Issue 19's done-when, second sentence, as one chain on one log per preset.

A log in each preset's format (levelX: inD/rounD; INTERACTION), written at 25 Hz in image axes,
turned and shifted off the RSU frame, is converted (units, rate, axes), aligned onto the twin's
lanes, and then accepted by ``ldt twin load --intersection 1``. The same accepted log, spoiled in
one way each (positions in cm, speeds in km/h, epoch milliseconds, the 25 Hz counter stamped as
10 Hz, mirrored axes) and loaded without conversion, is refused with a message that names the
problem. The presets' own conversions and the fit checks are tested in tests/twin/test_convert.py
and tests/twin/test_fit.py; this file puts the issue's sentence in one place.
"""

from __future__ import annotations

import numpy as np
import pytest

from testbed.cli import main
from testbed.twin.convert import convert_file, preset_spec
from testbed.twin.fit import align_log, apply_alignment
from testbed.twin.schema import load_log, write_log
from tests.twin.test_convert import interaction, levelx, truth  # noqa: F401 - the presets' files, as fixtures


@pytest.fixture(scope="module", params=["levelx", "interaction"])
def accepted(request, levelx, interaction, tmp_path_factory):  # noqa: F811
    """The preset's file converted in image axes, aligned, written: (its path, the log)."""
    tmp_path = tmp_path_factory.mktemp(request.param)
    src = (levelx if request.param == "levelx" else interaction)[0]
    raw_path, _ = convert_file(src, tmp_path / "raw.parquet", preset_spec(request.param, axes="image"))
    raw = load_log(raw_path)
    al = align_log(raw, 1)
    log = apply_alignment(raw, al.rotate_deg, al.translate, al.mirror)
    path = tmp_path / "aligned.parquet"
    write_log(log, path)
    return path, log


def _load(path, capsys) -> tuple[int, str]:
    code = main(["twin", "load", str(path), "--intersection", "1", "--json"])
    return code, capsys.readouterr().err


def test_the_converted_and_aligned_log_is_accepted(accepted, capsys):
    path, _ = accepted
    code, err = _load(path, capsys)
    assert code == 0, err


def _spoil(log, how: str):
    if how == "cm":  # a small scene, so that cm positions stay inside the schema's range
        small = log[np.hypot(log.x, log.y) < 19.0]
        return small.assign(x=small.x * 100, y=small.y * 100)
    if how == "km/h":
        return log.assign(v=log.v * 3.6, v_lon=log.v_lon * 3.6, v_lat=log.v_lat * 3.6)
    if how == "ms":
        return log.assign(t=(log.t + 1.7e9) * 1000)
    if how == "rate":  # its frames 0.04 s apart: a 25 Hz log's own stamps, not resampled to 10 Hz
        t0 = log.t.min()
        return log.assign(t=t0 + (log.t - t0) * 0.4)
    if how == "mirrored":
        return log.assign(y=-log.y, yaw=-log.yaw, v_lat=-log.v_lat)
    raise AssertionError(how)


@pytest.mark.parametrize("how, says", [("cm", "centimetres"), ("km/h", "km/h"), ("ms", "milliseconds"),
                                       ("rate", "(25 Hz)"), ("mirrored", "mirrored axes")])
def test_the_same_log_spoiled_is_refused_naming_the_problem(accepted, how, says, tmp_path, capsys):
    path, log = accepted
    bad = _spoil(log, how)
    out = tmp_path / "spoiled.parquet"
    write_log(bad, out)
    code, err = _load(out, capsys)
    assert code != 0 and says in err, err
