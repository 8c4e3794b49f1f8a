"""Twin folders (testbed.twin.folder): the shipped intersections are ones, a folder of one's own loads, and
anything else given as --twin is refused with a line that says what is missing."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pytest
import yaml

from testbed.errors import ProfileError, UserError
from testbed.twin import network
from testbed.twin.folder import (
    TWIN_PROFILE,
    TwinFolderError,
    add_twin_option,
    args_twin,
    check_twin_folder,
    shipped_twin_folder,
    shipped_twin_folders,
    twin_ref,
)
from testbed.twin.traffic import load_twin_profile
from testbed.twin.world import resolve_intersection

ROOT = Path(__file__).resolve().parents[2]


def _own_twin(tmp_path: Path, name: str = "my-junction") -> Path:
    """A twin folder of one's own: intersection #1's network sources and profile, ``network: .``."""
    folder = tmp_path / name
    shutil.copytree(network.NETWORKS_DIR / "intersection-1", folder, ignore=shutil.ignore_patterns(TWIN_PROFILE))
    data = yaml.safe_load((ROOT / "profiles" / "twin" / "intersection-1.yaml").read_text(encoding="utf-8"))
    data.update(name=name, network=".")
    (folder / TWIN_PROFILE).write_text(yaml.safe_dump(data), encoding="utf-8")
    return folder


def test_the_shipped_intersections_are_twin_folders_with_the_shipped_profile() -> None:
    assert [p.name for p in shipped_twin_folders()] == ["intersection-1", "intersection-2"]
    for n in (1, 2):
        folder = shipped_twin_folder(n)
        by_folder, by_number = load_twin_profile(folder), load_twin_profile(resolve_intersection(n))
        assert by_folder.name == by_number.name == f"intersection-{n}"
        assert by_folder.network == by_number.network and by_folder.rsu == by_number.rsu
        # one file: the folder's twin.yaml is the profile in profiles/twin/
        assert (folder / TWIN_PROFILE).resolve() == (ROOT / "profiles" / "twin" / f"intersection-{n}.yaml").resolve()


def test_twin_ref_is_the_one_place_both_options_meet(tmp_path: Path) -> None:
    folder = _own_twin(tmp_path)
    assert twin_ref(1) == twin_ref("1") == "intersection-1"
    assert twin_ref(None, folder) == str(folder / TWIN_PROFILE)
    assert twin_ref(str(folder)) == str(folder / TWIN_PROFILE)  # a folder given to --intersection also works
    assert twin_ref(None, None, required=False) is None
    with pytest.raises(TwinFolderError, match="not both"):
        twin_ref(1, folder)
    with pytest.raises(TwinFolderError, match="--intersection N .* or --twin DIR"):
        twin_ref(None, None)
    parser = argparse.ArgumentParser()
    parser.add_argument("--intersection")
    add_twin_option(parser)
    assert args_twin(parser.parse_args(["--twin", str(folder)])) == str(folder / TWIN_PROFILE)
    assert args_twin(parser.parse_args(["--intersection", "2"])) == "intersection-2"


def test_a_folder_that_is_not_a_twin_is_refused_with_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(TwinFolderError, match=r"does not exist \(make one with: ldt twin import"):
        check_twin_folder(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TwinFolderError, match=r"is not a twin folder: it has no twin.yaml"):
        twin_ref(None, tmp_path / "empty")
    (tmp_path / "f.yaml").write_text("name: x\n", encoding="utf-8")
    with pytest.raises(TwinFolderError, match="is not a twin folder: it is a file"):
        check_twin_folder(tmp_path / "f.yaml")
    assert isinstance(TwinFolderError("x"), UserError)


def test_a_twin_folder_of_ones_own_loads_and_builds_its_own_network(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("LDT_CACHE_DIR", str(tmp_path / "cache"))
    folder = _own_twin(tmp_path)
    profile = load_twin_profile(folder)
    assert profile.name == "my-junction" and profile.network == str(folder.resolve())
    from testbed.twin.world import intersection_geometry

    net, rsu_xy, _ = intersection_geometry(str(folder))
    assert net.is_file() and net.name == "my-junction.net.xml" and rsu_xy == (9.0, 9.0)
    assert net.is_relative_to(tmp_path / "cache")


def test_the_network_hash_ignores_the_profile_discoveries_and_map_sources(tmp_path: Path) -> None:
    folder = _own_twin(tmp_path)
    before = network.source_hash(folder)
    (folder / "discovered.yaml").write_text("junction: C\n", encoding="utf-8")
    (folder / "sources").mkdir()
    (folder / "sources" / "map.osm").write_text("<osm/>\n", encoding="utf-8")
    (folder / TWIN_PROFILE).write_text((folder / TWIN_PROFILE).read_text() + "# changed\n", encoding="utf-8")
    assert network.source_hash(folder) == before
    (folder / "intersection.nod.xml").write_text((folder / "intersection.nod.xml").read_text() + "\n")
    assert network.source_hash(folder) != before


def test_a_profile_naming_a_network_folder_without_sources_names_the_key(tmp_path: Path) -> None:
    folder = _own_twin(tmp_path)
    data = yaml.safe_load((folder / TWIN_PROFILE).read_text(encoding="utf-8"))
    data["network"] = "./roads"
    (folder / TWIN_PROFILE).write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ProfileError, match=r"network.*'\./roads' names the folder .*roads.*no build.netccfg"):
        load_twin_profile(folder)


def test_the_shipped_folders_discoveries_are_current() -> None:
    """``discovered.yaml`` of a shipped twin is what the import's discovery reads off its network now (after
    a change to a network: ``python3 -m testbed.twin.importer``)."""
    from testbed.twin.importer import shipped_discovered

    for folder in shipped_twin_folders():
        on_disk = yaml.safe_load((folder / "discovered.yaml").read_text(encoding="utf-8"))
        assert on_disk == yaml.safe_load(yaml.safe_dump(shipped_discovered(folder), sort_keys=False)), folder.name
    one = yaml.safe_load((shipped_twin_folder(1) / "discovered.yaml").read_text(encoding="utf-8"))
    assert {m["key"] for m in one["movements"]} >= {"S2C-right", "W2C-left"} and len(one["crosswalks"]) == 4


def test_every_twin_command_refuses_a_folder_that_is_not_a_twin_before_any_work(tmp_path: Path, capsys) -> None:
    from testbed.cli import main

    log = tmp_path / "x.csv"
    log.write_text("t\n")
    for argv in (["twin", "record", "--twin", str(tmp_path), "--out", str(tmp_path / "o.parquet")],
                 ["twin", "align", str(log), "--twin", str(tmp_path)],
                 ["twin", "load", str(log), "--twin", str(tmp_path)],
                 ["twin", "show", str(log), "--twin", str(tmp_path)],
                 ["twin", "convert", str(log), "--out", str(tmp_path / "o.csv"), "--twin", str(tmp_path)],
                 ["agents", "dataset", str(log), "--twin", str(tmp_path), "--direction", "right",
                  "--out", str(tmp_path / "d.npz")],
                 ["agents", "eval", "conventional", "--twin", str(tmp_path)],
                 ["twin", "record", "--intersection", "1", "--twin", str(tmp_path), "--out", str(tmp_path / "o.csv")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "is not a twin folder: it has no twin.yaml" in err or "not both" in err, (argv, err)
