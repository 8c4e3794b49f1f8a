"""The drive experiment's local range (issue 18): junction-centred by default in both modes, the RSU
selectable, and a bundle trained in the other range named in matrix.json."""

from __future__ import annotations

import json

import pytest

from testbed.drive import protocol as P
from testbed.drive.experiment import MatrixSpec
from testbed.drive.networked import pass_scenario
from testbed.errors import UserError


def test_both_modes_default_to_the_junction_centre_and_take_rsu():
    spec = MatrixSpec(mode="fast")
    assert spec.range_reference == "centre" and spec.env_config().range_reference == "centre"
    assert spec.to_dict()["range_reference"] == "centre"  # always recorded: no resume across ranges
    old = MatrixSpec(mode="fast", range_reference="rsu")
    assert old.env_config().range_reference == "rsu" and MatrixSpec.from_dict(old.to_dict()) == old
    with pytest.raises(UserError, match="range-reference"):
        MatrixSpec(mode="fast", range_reference="junction")
    base = {"name": "b", "rsus": [{"id": "rsu-1", "intersection": 1}], "cavs": [{"id": "cav", "rsu": "rsu-1"}]}
    assert pass_scenario(base, 2, "low", "conventional", 0, 1000)["drive"]["range_reference"] == "centre"
    assert pass_scenario(base, 2, "low", "conventional", 0, 1000,
                         range_reference="rsu")["drive"]["range_reference"] == "rsu"


def test_a_bundles_trained_range_is_read_from_its_manifest(tmp_path):
    for name, evaluation in (("new", {"local_range": {"reference": "centre", "radius_m": 15.0}}), ("old", {})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(json.dumps({"seed": 0, "evaluation": evaluation}))
    assert P.resolve_agent("local1", tmp_path / "new")[0].range_reference == "centre"
    assert P.resolve_agent("local1", tmp_path / "old")[0].range_reference is None  # made before: the RSU's
