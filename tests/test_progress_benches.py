"""Progress of the long jobs that report through ``testbed.progress``, driven with fakes (no link,
no namespace, no world): each job reports every unit it planned, so its display ends at 100 %
and its estimate is the planned share of the time."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest

from testbed.net.profile import load_profile
from testbed.net.shell import bench as shell_bench


def _rows(count: int, lost: np.ndarray | None = None) -> np.ndarray:
    """Receiver rows (seq, sent_ns, received_ns) of ``count`` datagrams, 5 ms apart in flight."""
    seq = np.arange(count)
    if lost is not None:
        seq = seq[~lost[:count]]
    sent = seq * 100_000
    return np.column_stack([seq, sent, sent + 5_000_000]).astype(np.int64)


@pytest.fixture
def fake_udp(monkeypatch):
    """udp_run and shell_udp_run without sockets: every datagram arrives, except a Gilbert-Elliott
    profile's, which loses bursts of 3 (1 in 100 datagrams starts one)."""

    def lost_of(profile, count):
        lost = np.zeros(count, dtype=bool)
        if profile is not None and profile.up.loss is not None and profile.up.loss.model == "gilbert-elliott":
            for start in range(0, count - 3, 100):
                lost[start:start + 3] = True
        return lost

    def udp_run(count, rate, size, profile=None, seed=1, **_):
        return _rows(count, lost_of(profile, count)), {"sent": count, "receiver_kernel_drops": 0, "counters": {}}

    def shell_udp_run(profile, count, rate, size, seed, realtime):
        return _rows(count, lost_of(profile, count)), {"sent": count, "counters": {}, "receiver_kernel_drops": 0,
                                                      "kernel_drops": 0}

    monkeypatch.setattr(shell_bench, "udp_run", udp_run)
    monkeypatch.setattr(shell_bench, "shell_udp_run", shell_udp_run)
    monkeypatch.setattr(shell_bench, "host_steal_ms", lambda: 0.0)


class _FakeRelay:
    def __init__(self, *_a, **_k) -> None:
        self.tcp = [("127.0.0.1", 1)]

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None


@pytest.fixture
def fake_iperf3(monkeypatch):
    """The rate check's iperf3 runs, each giving the goodput the shaper would (or 900 Mbps unshaped)."""
    wire = {"mbps": 900.0}

    class Server:
        port = 1

        def close(self) -> None:
            return None

    def result(mbps: float) -> dict:
        return {"end": {"sum_received": {"bits_per_second": mbps * 1e6}}}

    def relay_child(profile, **kw):
        wire["mbps"] = profile.up.rate.mbps * shell_bench.RELAY_PAYLOAD_SHARE
        return _FakeRelay()

    def shell_iperf3(profile, port, seconds, seed, realtime, offload):
        rate = profile.up.rate
        return 900.0 if rate is None else rate.mbps * shell_bench.SHELL_PAYLOAD_SHARE

    monkeypatch.setattr(shell_bench.shutil, "which", lambda _name: "/usr/bin/iperf3")
    monkeypatch.setattr(shell_bench, "_Iperf3Server", Server)
    monkeypatch.setattr(shell_bench, "_iperf3", lambda args, timeout: result(wire["mbps"]))
    monkeypatch.setattr(shell_bench, "RelayChild", relay_child)
    monkeypatch.setattr(shell_bench, "shell_iperf3", shell_iperf3)


@pytest.mark.parametrize("quick", [True, False])
def test_shell_bench_checks_report_every_planned_second(fake_udp, fake_iperf3, quick):
    """Each check's runs, weighed as it reports them, add up to what the display planned
    (``expected_s``): the bar reaches 100 % at the end, not before, and its shares are the runs'."""
    profile = load_profile("wifi-5ghz")
    for name, check in (("delay", shell_bench.check_delay), ("loss", shell_bench.check_loss),
                        ("rate", shell_bench.check_rate)):
        reported: list[float] = []
        check(profile, quick, 1, None, reported.append)
        assert len(reported) > 1, name  # the estimate moves within a check, not only between checks
        assert sum(reported) == pytest.approx(shell_bench.expected_s(name, quick)), name


def test_shell_bench_loss_rows_print_as_markdown(fake_udp):
    """The Gilbert-Elliott row names its burst counts as the Markdown table reads them (it read
    ``relay_bursts`` while the check wrote ``relayburst_lengths``: a KeyError after the whole run)."""
    profile = load_profile("wifi-5ghz")
    rows = shell_bench.check_loss(profile, True, 1, None)
    ge = next(r for r in rows if r["model"] == "gilbert-elliott")
    n = shell_bench._loss_count(True)
    assert ge["relay_bursts"] == ge["shell_bursts"] == len(range(0, n - 3, 100))
    assert ge["shell_mean_burst"] == pytest.approx(3.0)
    report = {"profile": profile.name, "quick": True, "date": "2026-12-21 07:00 UTC", "cpus": 2,
              "loadavg_before": (1.0, 1.0, 1.0), "loadavg_after": (1.0, 1.0, 1.0), "elapsed_s": 10.0,
              "results": rows}
    text = shell_bench.markdown(report)
    assert f"| 3.000 ({ge['shell_bursts']})" in text


def test_run_shell_bench_shows_progress_and_ends_at_100_percent(fake_udp, fake_iperf3, capsys):
    """``ldt link bench --mode shell``: a line at the start with the step, a last line with the whole
    share; ``progress=False`` (``--json``) writes nothing on stderr."""
    report = shell_bench.run_shell_bench("wifi-5ghz", checks=("delay", "loss"), quick=True,
                                         loads=("as-is",), progress=True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("ldt: link bench --mode shell: delay (as-is, default): 0 %")
    assert err[-1].startswith("ldt: link bench --mode shell: done, 100 % in ")
    assert {r["check"] for r in report["results"]} == {"delay", "loss"}
    shell_bench.run_shell_bench("wifi-5ghz", checks=("loss",), quick=True, progress=False)
    assert capsys.readouterr().err == ""


def test_estimate_from_weights_is_the_planned_share():
    """After the first run, taking just what was planned, the estimate left is the rest of the plan."""
    from testbed.progress import JobProgress, format_duration

    now = [0.0]
    total = shell_bench.expected_s("loss", True)
    first = shell_bench.run_s("direct", shell_bench.udp_s(shell_bench._loss_count(True), shell_bench.LOSS_RATE_PPS))
    with JobProgress("x", total=total, stream=io.StringIO(), tty=False, ticker=False, clock=lambda: now[0],
                     count=False) as bar:
        now[0] = first
        bar.advance(first)
        assert bar.line().endswith(f"about {format_duration(total - first)} left")


def _episode(seed: int):
    from testbed.rl.env import EpisodeResult

    return EpisodeResult(episode_seed=seed, steps=50 + seed, normalized_reward=0.5, mean_safety=1.0, mean_effi=0.3,
                         mean_dev=0.9, travel_time_s=5.0, min_ttc_s=2.0, collisions=0, collided_with=(),
                         near_misses=0, completed=True, timed_out=False, approach_steps=3, start_time_s=1.0,
                         start_objects_in_area=2, start_density_class="low", sumo_collisions=0)


class _FakeEnv:
    """What evaluate_policy asks of an environment, without a world."""

    def __init__(self) -> None:
        self.prepared: list[int] = []
        self.route = SimpleNamespace(key="1/right", name="the wrapped env's")
        self.traffic = "reactive"  # what evaluate_policy reports the episodes were driven among

    def prepare(self, seeds) -> None:
        self.prepared = list(seeds)

    def run_episode(self, policy, episode_seed: int = 0):
        return _episode(episode_seed)


def test_agents_eval_counts_episodes_through_the_real_evaluation_loop():
    """``ldt agents eval``: evaluate_policy drives its episodes through EpisodeProgress, which
    counts each one and names the next; the result is the wrapped env's, unchanged."""
    from testbed.progress import JobProgress
    from testbed.rl.driver import EpisodeProgress
    from testbed.rl.env import evaluate_policy

    stream = io.StringIO()
    env = _FakeEnv()
    with JobProgress("agents eval", total=3, unit="episodes", stream=stream, tty=False, ticker=False) as bar:
        wrapped = EpisodeProgress(env, bar)
        res = evaluate_policy(lambda obs: obs, 1, episodes=3, env=wrapped)
        assert bar.done == 3 and bar.step == ""
    assert env.prepared == [0, 1, 2] and wrapped.route.name == "the wrapped env's"
    assert res["episodes"] == 3 and res["steps"] == 50 + 51 + 52
    assert stream.getvalue().splitlines()[-1].startswith("ldt: agents eval: done, 3/3 episodes in ")


def test_agents_dataset_reports_every_part_of_its_work():
    """``ldt agents dataset``: reading each log, the fit checks, each log's transitions: as many
    parts as ``dataset_steps`` plans, each naming the next, the last naming none."""
    from testbed.rl.dataset import build_dataset, dataset_steps
    from testbed.rl.reward import RewardConfig
    from tests.rl.test_dataset import offset_abs_y_plus, tiny_log

    parts: list[tuple[float, str]] = []
    build_dataset([tiny_log(), tiny_log()], 1, "straight", RewardConfig(), lateral_offset=offset_abs_y_plus,
                  lane_width_m=3.0, advance=lambda amount, step: parts.append((amount, step)))
    assert sum(a for a, _ in parts) == dataset_steps(2) == 5
    assert [s for _, s in parts] == ["reading log 2 of 2", "fit checks", "transitions of log 1 of 2",
                                     "transitions of log 2 of 2", ""]


def test_node_bench_plan_counts_every_row_and_session():
    """``ldt node bench``'s weights: every CAV session of each security mode, every CP row (and the
    warm rows at the first CAV count), every download row by its CAV count, the raw transfer once."""
    from testbed.nodes.bench import PLAN_S, download_s, planned_s

    plan = planned_s((1, 5), (1, 25), 2.0, (1, 5), ("tcp", "quic", "direct", "raw"), ("on", "off"), 200.0)
    assert plan["sessions"] == pytest.approx(5 * 2 * PLAN_S["session"])
    assert plan["cp"] == pytest.approx(8 * (2.0 + PLAN_S["cp_row_extra"]) + 2 * (2.0 + PLAN_S["cp_row_extra"]))
    assert plan["downloads"] == pytest.approx(3 * 2 * (download_s(1) + download_s(5)) + PLAN_S["raw"])
    assert plan["end"] == pytest.approx(PLAN_S["end"] + 10 * PLAN_S["end_per_cp_row"])
    assert plan["total"] == pytest.approx(sum(v for k, v in plan.items() if k != "total"))
    # no warm rows, one mode, no raw transfer
    lean = planned_s((1,), (1,), 1.0, (1,), ("direct",), ("off",), None)
    assert lean["cp"] == pytest.approx(1.0 + PLAN_S["cp_row_extra"]) and lean["downloads"] == download_s(1)


class _FakeWorld:
    """What measure_flow reads of a SumoWorld: frames of one car passing, then gone."""

    step_s = 0.1

    def __init__(self, *_a, **_k) -> None:
        self.t = 0.0
        self.sumo = SimpleNamespace(simulation=SimpleNamespace(getStartingTeleportNumber=lambda: 0,
                                                               getPendingVehicles=lambda: ()))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def step(self):
        self.t += self.step_s
        here = self.t < 2.0
        return SimpleNamespace(t=self.t, sumo_id=["veh.1"] if here else [], v=np.array([5.0] if here else []))

    def objects_in_area(self, frame) -> int:
        return len(frame.sumo_id)


def test_twin_flow_reports_its_simulated_minutes(monkeypatch, capsys):
    """``python3 -m testbed.twin.flow``: a second of simulated time at a time, and the rest at the
    end, so the display counts exactly the minutes asked for, over every density and seed."""
    from testbed.twin import flow

    monkeypatch.setattr(flow, "SumoWorld", _FakeWorld)
    reported: list[float] = []
    res = flow.measure_flow(1, "low", 1, 0.0575, reported.append)  # 34.5 -> 34 frames: 3 seconds and 4 frames
    assert len(reported) == 4 and sum(reported) == pytest.approx(34 / 600)
    assert res["demand_per_h"] > 0
    assert flow.main(["--intersection", "1", "--density", "low", "high", "--seed", "1", "--minutes", "0.05"]) == 0
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == 2
    assert err.splitlines()[0].startswith("ldt: twin flow: low density, seed 1: 0/0.1 simulated min (0 %)")
    assert err.splitlines()[-1].startswith("ldt: twin flow: done, 0.1/0.1 simulated min in ")


class _FakeDownloader:
    """A download that is done at once: what bench_distribution reads of its result."""

    def __init__(self, *_a, **_k) -> None:
        return None

    def download(self, name: str):
        return SimpleNamespace(ok=True, latency_to_last_byte_ms=10.0, latency_to_loaded_ms=20.0, bytes_total=100,
                               image_bytes=90, chunk_log=[1, 2])


def test_download_bench_reports_each_download(monkeypatch):
    """``ldt node download-bench``: one report per download, the warm-up round first (``--repeat 1``:
    2 rounds of both paths), the downloads themselves faked."""
    from pathlib import Path

    from testbed.nodes import download
    from testbed.nodes.transport import bench_distribution

    monkeypatch.setattr(download, "Downloader", _FakeDownloader)
    steps: list[str] = []
    res = bench_distribution(str(Path(__file__).resolve().parents[1] / "agents" / "intersection-1-right"), repeat=1,
                             advance=lambda amount, step: steps.append(step))
    assert steps == ["round 1 of 2 (warm-up)"] * 2 + ["round 2 of 2"] * 2
    assert res["paths"]["tuf"]["n"] == res["paths"]["signed"]["n"] == 1


def test_ldt_run_drive_shows_seconds_and_time_left_on_a_pipe(capsys):
    """``ldt run``'s drive on a pipe: a line on stderr at the start and at the end with the seconds
    driven (the rich bar it had printed nothing there until the run was over); the notes stay
    plain lines through ``echo``."""
    from testbed.nodes.orchestrator import _Display

    echoed: list[str] = []
    d = _Display(True, echoed.append, 10.0)
    d.start()
    d.event({"event": "tick", "objects": 3, "misses": 0})
    d.update(4.0)
    assert d.progress.line().startswith("drive: objects 3 · deadline misses 0: 4/10 s (40 %)")
    d.note("cav-1: pass over")
    d.stop(finished=True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("ldt: drive: 0/10 s (0 %), 0:00 elapsed")
    assert err[-1].startswith("ldt: drive: done, 10/10 s in ")
    assert echoed == ["cav-1: pass over"]
    stopped = _Display(True, echoed.append, 10.0)
    stopped.start()
    stopped.update(2.5)
    stopped.stop(finished=False)
    assert capsys.readouterr().err.splitlines()[-1].startswith("ldt: drive: stopped, 2.5/10 s in ")


def test_ldt_report_counts_its_parts(tmp_path, capsys):
    """``ldt report``: the verdicts, the measures, the tables and each plot, then done; a folder that
    is not a run stays a one-line error (no progress line before it)."""
    from pathlib import Path

    from testbed.errors import UserError
    from testbed.kpi.report import REPORT_PARTS, write_report

    run = Path(__file__).parent / "fixtures" / "run-small"
    write_report(run, tmp_path / "r", progress=True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"ldt: report: {REPORT_PARTS[1]}: 1/{len(REPORT_PARTS)} parts")
    assert err[-1].startswith(f"ldt: report: done, {len(REPORT_PARTS)}/{len(REPORT_PARTS)} parts in ")
    with pytest.raises(UserError, match="not a run folder"):
        write_report(tmp_path, tmp_path / "r2", progress=True)
    with pytest.raises(UserError, match="no results.csv"):
        write_report(run, tmp_path / "r3", experiment=tmp_path, progress=True)
    assert capsys.readouterr().err == ""


def test_ldt_run_start_up_counts_the_nodes_ready(capsys):
    """``ldt run``'s start-up (8-30 s here) before the drive: the nodes ready of all, then the drive;
    a run that fails while starting says how far it got."""
    from testbed.nodes.orchestrator import _Display

    echoed: list[str] = []
    d = _Display(True, echoed.append, 5.0)
    d.start_up(3)
    for node in ("world-rsu-1", "links", "cav-1"):
        d.ready(node)
    d.start()
    d.stop(finished=True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("ldt: start-up: 0/3 nodes ready (0 %)")
    assert err[1].startswith("ldt: start-up: done, 3/3 nodes ready in ")
    assert err[2].startswith("ldt: drive: 0/5 s") and err[-1].startswith("ldt: drive: done, 5/5 s")
    assert echoed == ["world-rsu-1 ready", "links ready", "cav-1 ready"]
    failed = _Display(True, echoed.append, 5.0)
    failed.start_up(3)
    failed.ready("world-rsu-1")
    failed.stop(finished=False)
    assert capsys.readouterr().err.splitlines()[-1].startswith("ldt: start-up: stopped, 1/3 nodes ready in ")
