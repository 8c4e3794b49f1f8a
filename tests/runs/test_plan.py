"""The run plan: typed, exact through plan.json, carrying the resolved link profiles, refusing bad files."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
from pathlib import Path

import pytest
import yaml

import testbed.net.profile as net_profile
from testbed.config import REPO_ROOT
from testbed.net.profile import load_profile
from testbed.nodes.bench import LinksProcess
from testbed.nodes.cav_node import cav_ranges
from testbed.nodes.orchestrator import make_plan
from testbed.runs.plan import PLAN_VERSION, Plan, PlanError, load_plan, read_plan
from testbed.runs.scenario import parse_scenario

LINKS = REPO_ROOT / "profiles" / "links"
BASE = {
    "name": "t",
    "seed": 4,
    "rsus": [{"id": "rsu-1", "intersection": 1}, {"id": "rsu-2", "intersection": 2, "density": "low"}],
    "cavs": [{"id": "cav", "rsu": "rsu-1", "count": 2, "spacing_s": 2.0},
             {"id": "ego", "rsu": "rsu-2", "drive": "closed", "episode": 3, "stopped_car_m": 20.0}],
    "faults": [{"kind": "outage", "cav": "cav-1", "link": "mmwave+wifi", "after_bytes": 1000, "duration_s": 2.0},
               {"kind": "kill", "at_s": 3.0, "node": "cloud"},
               {"kind": "stall", "at_s": 4.0, "node": "rsu-1", "duration_s": 0.5}],
    "download": {"transport": "quic"},
    "cavs_per_process": 2,
}


def _plan(tmp_path: Path, **over) -> Plan:
    data = copy.deepcopy(BASE)
    data.update(over)
    return make_plan(parse_scenario(data, source="t.yaml"), tmp_path)


def test_plan_round_trips_exactly_through_plan_json(tmp_path):
    plan = _plan(tmp_path)
    assert Plan.from_json(plan.to_json()) == plan
    path = plan.write(tmp_path)
    assert path == tmp_path / "plan.json"
    back = read_plan(tmp_path)
    assert back == plan and back.to_json() == plan.to_json()
    assert load_plan(path) == plan
    # typed all the way down: tuples stay tuples, optional fields stay None
    assert back.download.prefer == ("mmwave", "wifi", "cellular")
    assert back.cav_processes == {"cavs-1": ("cav-1", "cav-2"), "cavs-2": ("ego",)}
    assert back.cavs["ego"].episode == 3 and back.cavs["cav-1"].episode is None
    assert back.faults[0].after_bytes == 1000 and back.faults[1].node == "cloud"
    assert back.rsus["rsu-1"].quic_listen is not None
    assert all(isinstance(pair, tuple) for link in back.links for pair in link.udp + link.tcp)


def test_plan_json_holds_each_links_resolved_profile(tmp_path):
    _plan(tmp_path).write(tmp_path)
    raw = json.loads((tmp_path / "plan.json").read_text())
    assert raw["plan_version"] == PLAN_VERSION
    by_name = {link["name"]: link for link in raw["links"]}
    for name, role, file in [("cav-1.wifi", "wifi", "wifi-5ghz.yaml"), ("cav-2.mmwave", "mmwave", "mmwave-60ghz.yaml"),
                             ("ego.cellular", "cellular", "cellular.yaml"), ("rsu-2.backhaul", "backhaul",
                                                                             "backhaul.yaml")]:
        profile = by_name[name]["profile"]
        source = LINKS / file
        assert by_name[name]["role"] == role
        assert profile["content"] == yaml.safe_load(source.read_text())  # the content, as the YAML gave it
        assert profile["sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
        assert Path(profile["source"]) == source.resolve() and profile["ref"] == file.removesuffix(".yaml")
        assert profile["name"] == profile["content"]["name"]
    trace = by_name["cav-1.mmwave"]["profile"]["traces"]
    assert [Path(t["path"]).name for t in trace] == ["mmwave-60ghz.trace"]
    assert trace[0]["sha256"] == hashlib.sha256(Path(trace[0]["path"]).read_bytes()).hexdigest()
    # rebuilt from the plan, the profile is the one the file describes
    plan = read_plan(tmp_path)
    for name, file in [("cav-1.wifi", "wifi-5ghz"), ("cav-1.mmwave", "mmwave-60ghz"), ("ego.cellular", "cellular")]:
        rebuilt, direct = plan.link_profile(name), load_profile(file)
        assert (rebuilt.down, rebuilt.up, rebuilt.range_m, rebuilt.outages) == \
            (direct.down, direct.up, direct.range_m, direct.outages)


def _mutated(tmp_path: Path, mutate) -> Path:
    _plan(tmp_path).write(tmp_path)
    path = tmp_path / "plan.json"
    data = json.loads(path.read_text())
    mutate(data)
    path.write_text(json.dumps(data))
    return path


def _link_index(data: dict, name: str) -> int:
    return [link["name"] for link in data["links"]].index(name)


@pytest.mark.parametrize("mutate, where", [
    (lambda d: d.pop("plan_version"), "plan_version: None"),
    (lambda d: d.update(plan_version=PLAN_VERSION + 1), f"plan_version: {PLAN_VERSION + 1}"),
    (lambda d: d["cavs"]["cav-1"].pop("speed_kmh"), "cavs.cav-1.speed_kmh: is missing"),
    (lambda d: d["cavs"]["cav-1"].update(speed_kmh="fast"), "cavs.cav-1.speed_kmh: expected a number"),
    (lambda d: d["cavs"]["cav-1"].update(v2i_range_m=30.0), "cavs.cav-1.v2i_range_m: unknown key"),
    (lambda d: d.update(extra=1), "extra: unknown key"),
    (lambda d: d["links"][0].update(seed="7"), "links[0].seed: expected an integer"),
    (lambda d: d["links"][1].update(udp=[["127.0.0.1:1"]]), "links[1].udp[0]: expected a list of 2"),
    (lambda d: d["download"].update(prefer="mmwave"), "download.prefer: expected a list"),
    (lambda d: d["cp"].update(lowlatency=1), "cp.lowlatency: expected true or false"),
    (lambda d: d["cavs"]["cav-1"].update(rsu="rsu-9"), "cavs.cav-1.rsu: 'rsu-9' is not a planned RSU"),
    (lambda d: d["cav_processes"]["cavs-1"].append("cav-7"), "cav_processes.cavs-1: 'cav-7' is not a planned CAV"),
    (lambda d: d["links"].pop(_link_index(d, "cav-2.mmwave")), "links: CAV 'cav-2' has no mmwave link"),
    (lambda d: d["links"][_link_index(d, "cav-1.wifi")]["profile"].pop("sha256"), ".profile.sha256: is missing"),
    (lambda d: d["rsus"].update(x=[]), "rsus.x: expected an object"),
])
def test_a_malformed_plan_is_one_line_naming_the_file_and_key(tmp_path, mutate, where):
    path = _mutated(tmp_path, mutate)
    with pytest.raises(PlanError) as exc:
        read_plan(tmp_path)
    message = str(exc.value)
    assert message.startswith(f"{path}: ") and where in message and "\n" not in message


def test_a_plan_that_is_not_json_or_not_there(tmp_path):
    _plan(tmp_path).write(tmp_path)
    path = tmp_path / "plan.json"
    path.write_text(path.read_text()[:500])  # torn
    with pytest.raises(PlanError, match=r"plan\.json: not valid JSON"):
        read_plan(tmp_path)
    with pytest.raises(PlanError, match="does not exist"):
        read_plan(tmp_path / "elsewhere")


def test_a_plan_from_before_the_typed_plan_is_refused_as_another_version():
    old = REPO_ROOT / "tests" / "fixtures" / "run-small" / "plan.json"
    if "plan_version" in json.loads(old.read_text()):
        pytest.skip("the fixture was re-recorded with a typed plan")
    with pytest.raises(PlanError, match="plan_version: None: this ldt reads plan version"):
        load_plan(old)


def test_a_tampered_profile_in_the_plan_is_refused_by_the_profile_parser(tmp_path):
    def tamper(d):
        d["links"][_link_index(d, "cav-1.wifi")]["profile"]["content"]["range_m"] = -5

    path = _mutated(tmp_path, tamper)
    plan = read_plan(tmp_path)  # well-formed: the profile's own rules are the profile parser's
    i = [link.name for link in plan.links].index("cav-1.wifi")
    with pytest.raises(net_profile.ProfileError) as exc:
        plan.link_profile("cav-1.wifi")
    message = str(exc.value)
    assert message.startswith(f"{path}: links[{i}].profile.content: range_m:") and "\n" not in message


def test_a_changed_capacity_trace_is_refused(tmp_path):
    trace = tmp_path / "cap.trace"
    trace.write_text("1\n2\n3\n")
    prof = tmp_path / "traced.yaml"
    prof.write_text(yaml.safe_dump({"name": "traced", "range_m": 30.0, "both": {"rate": {"trace": "cap.trace"}}}))
    plan = _plan(tmp_path, links={"wifi": str(prof)})
    assert plan.link_profile("cav-1.wifi").down.rate.trace.opportunities_ms == (1, 2, 3)
    trace.write_text("1\n2\n4\n")
    with pytest.raises(PlanError, match="changed since the run was planned"):
        plan.link_profile("cav-1.wifi")


def _short_profiles(tmp_path: Path, mmwave_range_m: float | None = 12.0, wifi_range_m: float | None = 30.0) -> dict:
    out = {}
    for role, rng in (("wifi", wifi_range_m), ("mmwave", mmwave_range_m)):
        data = {"name": f"{role}-test", "both": {"delay": {"base_ms": 0.2}, "rate": {"mbps": 500.0}}}
        if rng is not None:
            data["range_m"] = rng
        path = tmp_path / f"{role}-test.yaml"
        path.write_text(yaml.safe_dump(data))
        out[role] = str(path)
    return out


def test_nodes_read_profiles_from_the_plan_never_by_name(tmp_path, monkeypatch):
    files = _short_profiles(tmp_path)
    plan = _plan(tmp_path, links=files)
    plan.write(tmp_path)
    for f in files.values():  # the profile files go after staging: the plan still has them
        Path(f).unlink()

    def refuse(*args, **kwargs):
        raise AssertionError(f"a profile was loaded by name: {args}")

    monkeypatch.setattr(net_profile, "load_profile", refuse)
    monkeypatch.setattr(net_profile, "resolve_profile_path", refuse)
    back = read_plan(tmp_path)
    assert back.link_profile("cav-1.mmwave").range_m == 12.0
    assert cav_ranges(back, "cav-2") == {"wifi": 30.0, "mmwave": 12.0}


def test_the_links_process_runs_its_links_from_the_plan_after_the_profile_is_deleted(tmp_path):
    files = _short_profiles(tmp_path)
    plan = _plan(tmp_path, links=files)
    for f in files.values():
        Path(f).unlink()
    links = [lk for lk in plan.links if lk.name in ("cav-1.wifi", "cav-1.mmwave")]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # a links-only plan (no nodes, so no follow_cav): the links process as ldt run starts it
    links = [dataclasses.replace(lk, follow_cav=None) for lk in links]
    lp = LinksProcess(run_dir, links)  # waits for its "ready": every relay is up
    try:
        assert sorted(lp.ready["links"]) == ["cav-1.mmwave", "cav-1.wifi"]
    finally:
        lp.stop()
    counters = json.loads((run_dir / "links" / "counters.json").read_text())
    # how the relays were timed is part of what the run folder says (as root here: SCHED_FIFO was granted)
    for name in ("cav-1.mmwave", "cav-1.wifi"):
        timing = counters[name]["timing"]
        assert timing["config"] == json.loads(json.dumps(plan.links_realtime.as_dict()))
        assert all(v in ("on", "off") or v.startswith("refused: ") for v in timing["mechanisms"].values())
        if os.geteuid() == 0:
            assert timing["mechanisms"]["sched_fifo"] == "on" and timing["mechanisms"]["mlockall"] == "on"


def test_the_plan_carries_how_the_relays_are_timed(tmp_path):
    """The scenario's ``links.realtime`` (default: the testbed's preset) is resolved into the plan, so a run
    folder says how its relays asked to be timed; a typo is refused naming the key."""
    from testbed.errors import ProfileError
    from testbed.net.realtime import DEFAULT_PRESET, PRESETS

    assert _plan(tmp_path).links_realtime == PRESETS[DEFAULT_PRESET]
    off = _plan(tmp_path, links={"realtime": "off"})
    assert off.links_realtime == PRESETS["off"] and Plan.from_json(off.to_json()).links_realtime == PRESETS["off"]
    own = tmp_path / "rt.yaml"
    own.write_text("base: rt\nsched_fifo_priority: 10\n")
    assert _plan(tmp_path, links={"realtime": str(own)}).links_realtime.sched_fifo_priority == 10
    with pytest.raises(ProfileError, match=r"t.yaml: links.realtime: .*'rtt'.*presets: off, rt"):
        _plan(tmp_path, links={"realtime": "rtt"})
    raw = json.loads(off.to_json())
    raw["links_realtime"]["sched_fifo_priority"] = "high"
    with pytest.raises(PlanError, match="links_realtime.sched_fifo_priority: expected an integer"):
        Plan.from_json(json.dumps(raw))
