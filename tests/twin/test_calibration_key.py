"""``traffic.calibration``: a twin profile says whose calibrated drivers, cyclists and pedestrians it uses.

An imported twin has no observed drivers of its own; before this key its profile held a silent copy of
intersection 1's, so nothing said whose they were and no one key changed them. Pure tests: profiles
parsed from memory, no network built.
"""

from __future__ import annotations

import copy

import pytest

from testbed.errors import ProfileError
from testbed.twin.importer import profile_data
from testbed.twin.traffic import NO_CALIBRATION, load_twin_profile, parse_twin_profile, read_twin_profile_data


def _own_profile(tmp_path, **traffic):
    """Intersection 1's profile data without its behaviour sections, at a path of its own."""
    data, _ = read_twin_profile_data("intersection-1")
    data = copy.deepcopy(data)
    for key in ("drivers", "cyclist", "pedestrian"):
        data["traffic"].pop(key)
    data["traffic"] |= traffic
    return data, str(tmp_path / "twin.yaml")


def test_the_named_twins_behaviour_is_used_and_own_sections_win(tmp_path):
    one = load_twin_profile("intersection-1")
    two = load_twin_profile("intersection-2")
    assert one.traffic.drivers != two.traffic.drivers  # else the test could not tell them apart
    data, src = _own_profile(tmp_path, calibration="intersection-2")
    p = parse_twin_profile(data, source=src)
    assert p.traffic.calibration == "intersection-2"
    assert (p.traffic.drivers, p.traffic.cyclist, p.traffic.pedestrian) == \
        (two.traffic.drivers, two.traffic.cyclist, two.traffic.pedestrian)
    assert p.traffic.approaches == one.traffic.approaches  # only the behaviour is borrowed
    data["traffic"]["drivers"] = {"calm": {"share": 1.0, "sigma": 0.1}}
    p = parse_twin_profile(data, source=src)
    assert list(p.traffic.drivers) == ["calm"] and p.traffic.cyclist == two.traffic.cyclist


def test_none_is_sumos_default_driver_and_a_shipped_twin_names_no_calibration(tmp_path):
    data, src = _own_profile(tmp_path, calibration=NO_CALIBRATION)
    p = parse_twin_profile(data, source=src)
    assert list(p.traffic.drivers) == ["normal"] and p.traffic.calibration == NO_CALIBRATION
    shipped = load_twin_profile("intersection-1")
    assert shipped.traffic.calibration is None


@pytest.mark.parametrize("value, says", [
    ("intersection-9", "no such twin profile"),
    ("./missing.yaml", "calibration"),
    (3, "calibration"),
])
def test_a_bad_calibration_is_refused_naming_the_key(tmp_path, value, says):
    data, src = _own_profile(tmp_path, calibration=value)
    with pytest.raises(ProfileError) as err:
        parse_twin_profile(data, source=src)
    assert "traffic.calibration" in str(err.value) and says in str(err.value)


def test_a_profile_that_borrows_cannot_lend(tmp_path):
    lender, src = _own_profile(tmp_path, calibration="intersection-1")
    (tmp_path / "lender").mkdir()
    import yaml

    (tmp_path / "lender" / "twin.yaml").write_text(yaml.safe_dump(lender))
    data, src = _own_profile(tmp_path, calibration="./lender/twin.yaml")
    with pytest.raises(ProfileError, match="borrows its own behaviour"):
        parse_twin_profile(data, source=src)


def test_an_import_names_its_calibration_instead_of_copying_drivers():
    discovered = {"approaches": [{"edge": "S2C", "movements": {"right": "C2E", "left": "C2W"}}]}
    data = profile_data("mine", discovered, "right", (9.0, 9.0), 50.0, 5.0, 15.0, "d", calibration="intersection-2")
    assert data["traffic"]["calibration"] == "intersection-2"
    assert not {"drivers", "cyclist", "pedestrian"} & set(data["traffic"])
