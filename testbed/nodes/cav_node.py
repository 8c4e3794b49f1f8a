"""The CAV process: one or more CAVs, each with its own radio sessions, CP receiver and downloader.

Per CAV, every radio is its own zenoh **client** session with one endpoint,
its link relay (``bus.client_via``), so a flow stays on its link:

* ``wifi``: ``udp/`` through the Wi-Fi UDP relay, CP (best effort);
* ``wifi_tcp``: ``tcp/`` through the Wi-Fi link's TCP relay (same link model:
  same capacity, loss and range), the download's Wi-Fi fallback;
* ``mmwave``: ``tcp/`` through the mmWave TCP relay (or ``udp/...?rel=1``,
  QUIC, through its UDP relay), the download;
* ``cellular``: ``tcp/`` through the cellular relay to the cloud's router, the
  download's last fallback (CAV -> cloud -> backhaul -> RSU) and the control plane.

Wi-Fi and mmWave sessions are opened when the CAV comes inside their own
link's range and closed when it leaves (its distance to the RSU from the world
bus, ``range_m`` of the link's profile as the plan carries it, by the one
range rule ``testbed.net.range.in_range``: a link with no ``range_m`` is always
in range): the Wi-Fi radios follow the Wi-Fi link, the mmWave radio the mmWave
link (``radio_wants``). The CAV subscribes to CP only while in the Wi-Fi
range (``cav_state.in_range``). The download starts on entering the first of
the two ranges (the V2I range), and resumes while the CAV is in either.

Every world frame (10 Hz) is a control step. What the CAV decides (radios by range, the
download start, CP freshness, local or conventional mode, fusion in the CAV's frame, the CP
watchdog that re-subscribes and re-arms the liveliness watch) is ``cav_logic.CavLogic``, a pure
state machine with the clock passed in; this process only moves messages: it hands the logic
every world frame, CP datagram (stamped first thing in the callback), radio and liveliness event
and loaded agent, under one lock per CAV, and carries out what comes back (radio sessions,
download thread, control on the world bus, table rows). A CP stream that went silent (RSU dead,
link down) is noticed at the first step where the newest message is older than ``max_age_s``:
the CAV then stays on (or falls back to) its onboard planner.

The stop (``stop`` on stdin, SIGTERM, SIGINT) takes at most ``STOP_BUDGET_S`` plus the tables'
conversion, whatever zenoh is doing: a zenoh close to a peer that is frozen or gone (an RSU whose
Wi-Fi session the CAV is re-opening) blocks ~10 s, past the orchestrator's grace, so every session
is closed on a thread of its own and left running at the deadline, and the process ends with
``os._exit`` once its tables are closed and its log flushed (``CavNode._stop``, ``main``).

Tables: ``cp_rx`` (one row per CP message received: latency, seq, bytes),
``cp_direct`` (the same messages over the direct path: the middleware's own
cost), ``cp_rejects`` (messages refused, by reason: malformed, unsigned, badly signed, another
RSU's, stale, from the future, implausible, replayed; ``cp_auth``), ``cav_state`` (one row
per CAV and step), ``cp_fused`` (each fused CP object against ground truth, per
step), ``downloads`` / ``download_chunks``, ``capacity``.
"""

from __future__ import annotations

import collections
import json
import queue
import threading
import time

import numpy as np
import zenoh

from testbed.nodes import bus, cp_auth
from testbed.nodes.cav_logic import (
    CAR_LENGTH_M,
    CAR_WIDTH_M,
    RADIO_LINK,
    V2I_LINKS,
    CavConfig,
    CavLogic,
    StepOut,
    radio_wants,
)
from testbed.nodes.rsu_logic import rsu_map_origin
from testbed.nodes.runtime import STOP_BUDGET_S, NodeContext, end_process, unpack_arrays
from testbed.nodes.transport import ZenohTransport
from testbed.rl.kinematics import BicycleState
from testbed.runs.plan import CavPlan, Plan
from testbed.runs.tables import Table

__all__ = ["cav_ranges", "radio_wants", "RADIO_LINK", "V2I_LINKS", "Radio", "Cav", "CavNode", "main"]


def _ms(t_ns: int | None, t0_ns: int | None) -> float | None:
    return None if t_ns is None or not t0_ns else (t_ns - t0_ns) / 1e6


def _rtt_ms(plan: Plan, cav_id: str, role: str) -> float:
    """The base round trip (ms) of the CAV's link of ``role``, from its profile (jitter left out)."""
    prof = plan.link_profile(plan.cav_link(cav_id, role).name)
    return prof.down.delay.base_ms + prof.up.delay.base_ms


def cav_ranges(plan: Plan, cav_id: str) -> dict[str, float | None]:
    """The range (m) of the CAV's Wi-Fi and mmWave links, from the profiles the plan carries
    (None: that link has no range, it is always in range)."""
    return {role: plan.link_profile(plan.cav_link(cav_id, role).name).range_m for role in V2I_LINKS}


def cav_range_centre(plan: Plan, cav_id: str) -> tuple[float, float]:
    """The centre (RSU frame, m) of the local range the CAV's mode switch uses, as the run was planned
    (``CavPlan.range_centre``: ``testbed.rl.env.range_centre`` of its RSU's twin by the drive's
    ``range_reference``, the rule the world's pass follows in ``world_node.ClosedLoopCav``), so the CAV
    hands over where the world's pass begins. Read from the plan: importing the RL environment (and
    the twin behind it) into the CAV's process gave its garbage collector more to walk, and a full
    pass then cost the Wi-Fi capacity probe half its rate (runtime.GcWatch now freezes them)."""
    return (float(plan.cavs[cav_id].range_centre[0]), float(plan.cavs[cav_id].range_centre[1]))


#: a radio's connect attempts: the first waits ``connect_first_ms`` (its link's handshake round trips
#: and a floor for the session open's CPU), each failed one doubles it, up to ``CONNECT_MAX_MS``
CONNECT_MIN_MS = 100
CONNECT_RTTS = 6  # TCP, TLS and zenoh's InitSyn/OpenSyn are ~4 round trips; 2 more for jitter
CONNECT_MAX_MS = 1000
#: the least time between two connect attempts (a refused connect returns at once)
CONNECT_PAUSE_S = 0.1


def agent_route(twin_id: str, spec: CavPlan, approach: str | None) -> tuple[str, str, str | None]:
    """(intersection, movement, approach) that the agent this CAV takes must be signed for: its RSU's
    twin and its own route, or, for the paper's cross-check (``spec.agent_intersection``), the named
    agent's own intersection and no approach (an approach binds only at the agent's own twin,
    ``manifest.route_problem``). The plan is the operator's, so no reply can widen what is taken."""
    if spec.agent_intersection is not None:
        return spec.agent_intersection, spec.direction, None
    return twin_id, spec.direction, approach


def connect_first_ms(rtt_ms: float) -> int:
    """The first connect attempt's timeout over a link of round trip ``rtt_ms`` (base delays).

    Why not zenoh's usual 1 s: a lost handshake datagram (the Wi-Fi session's InitSyn at the range
    edge, where the link loses most) held the radio for the whole timeout before the next try, and
    the CAV missed ~10 CP messages of its pass; a timeout of a few round trips costs one short retry."""
    return int(min(CONNECT_MAX_MS, CONNECT_MIN_MS + CONNECT_RTTS * max(0.0, rtt_ms)))


def connect_timeouts_ms(first_ms: int) -> list[int]:
    """The timeouts of successive failed attempts, from ``first_ms`` doubling to ``CONNECT_MAX_MS``
    (the last value repeats)."""
    out = [max(1, min(int(first_ms), CONNECT_MAX_MS))]
    while out[-1] < CONNECT_MAX_MS:
        out.append(min(out[-1] * 2, CONNECT_MAX_MS))
    return out


class Radio:
    """One radio's zenoh session, opened and closed from a background thread on request.

    Each session it opens has a generation number (1, 2, ...); ``on_open(session, gen)`` declares
    what the session carries and ``on_event(is_open, gen)`` tells the CAV's logic, so an event of
    an older session (a late callback) is told apart from the current one's.

    Connect attempts time out after ``connect_timeouts_ms(connect_first_ms)``: a short first one,
    doubled after each failure up to ``CONNECT_MAX_MS``, back to the first once a session opened.
    ``opener(endpoint, timeout_ms, lowlatency)`` opens one session (``bus.client_via``; a test's
    stand-in) and raises ``zenoh.ZError`` when it cannot."""

    def __init__(self, name: str, endpoint: str, log, on_open=None, lowlatency: bool = False,
                 on_event=None, connect_first_ms: int = CONNECT_MAX_MS, opener=None) -> None:
        self.name = name
        self.timeouts_ms = connect_timeouts_ms(connect_first_ms)
        # the latest connect attempts' timeouts, in order (what the radio did; bounded for a long outage)
        self.attempts: collections.deque[int] = collections.deque(maxlen=64)
        self._opener = opener or (lambda ep, timeout_ms, lowlatency: bus.client_via(
            ep, timeout_ms=timeout_ms, lowlatency=lowlatency))
        self.endpoint = endpoint
        self.lowlatency = lowlatency  # zenoh's low-latency transport (bus module doc): the CP radio
        self.log = log
        self.on_open = on_open
        self.on_event = on_event
        self.session: zenoh.Session | None = None
        self.handles: list = []
        self.gen = 0
        self.why_down = "not opened yet"
        self._want = False
        self._reopen = False
        self._cv = threading.Condition()
        self._stop = False
        self.opened_ns: int | None = None
        self._closers: list[threading.Thread] = []
        self._thread = threading.Thread(target=self._loop, name=f"radio-{name}", daemon=True)
        self._thread.start()

    def want(self, up: bool) -> None:
        with self._cv:
            if self._want != up:
                self._want = up
                self._cv.notify_all()

    def reopen(self) -> None:
        """Close the session and open a fresh one (while it is wanted)."""
        with self._cv:
            self._reopen = True
            self._cv.notify_all()

    def wait_open(self, timeout_s: float) -> zenoh.Session | None:
        with self._cv:
            self._cv.wait_for(lambda: self.session is not None or self._stop, timeout=timeout_s)
            return self.session

    def swap_handle(self, old, new) -> bool:
        """Replace ``old`` among the open session's handles by ``new`` (False: the session is gone)."""
        with self._cv:
            if self.session is None:
                return False
            self.handles = [new if h is old else h for h in self.handles]
            if new not in self.handles:
                self.handles.append(new)
            return True

    def _loop(self) -> None:
        failed = 0  # failed attempts since the last session opened
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._stop or self._reopen
                                  or (self._want != (self.session is not None)))
                if self._stop:
                    return
                want = self._want
                reopen, self._reopen = self._reopen, False
            if reopen:
                self._close()
                continue
            if want:
                timeout_ms = self.timeouts_ms[min(failed, len(self.timeouts_ms) - 1)]
                self.attempts.append(timeout_ms)
                t0 = time.monotonic()
                try:
                    s = self._opener(self.endpoint, timeout_ms, self.lowlatency)
                except zenoh.ZError as exc:
                    failed += 1
                    self.why_down = f"connect failed ({timeout_ms} ms): {exc}"
                    pause = CONNECT_PAUSE_S - (time.monotonic() - t0)  # a timed-out attempt waited already
                    if pause > 0:
                        with self._cv:  # a pause before the next try, cut short by the stop
                            self._cv.wait_for(lambda: self._stop, timeout=pause)
                    continue
                failed = 0
                gen = self.gen + 1
                handles = self.on_open(s, gen) if self.on_open else []
                with self._cv:
                    late = self._stop  # opened while the stop was told: nobody will close it but us
                    if not late:
                        self.session, self.handles, self.gen = s, handles, gen
                        self.opened_ns = time.time_ns()
                        self.why_down = ""
                    self._cv.notify_all()
                if late:
                    self._let_go(s, handles, gen)
                    return
                if self.on_event:
                    self.on_event(True, gen)
                self.log.info("%s: session %d open via %s", self.name, gen, self.endpoint)
            else:
                failed = 0  # out of range: the next entry starts from the first timeout again
                self._close()

    def _close(self) -> None:
        """Let go of the session; it is closed on a thread of its own.

        ``Session.close()`` of a client whose peer vanished (frozen past the lease, or gone) blocks
        for about 9 s (zenoh 1.x waits for its reconnection task), and a fresh session must not
        wait for it: it opens the moment the peer answers again."""
        with self._cv:
            s, handles, gen = self.session, self.handles, self.gen
            self.session, self.handles = None, []
            self.why_down = "out of range"
            self._cv.notify_all()
        if s is not None:
            if self.on_event:
                self.on_event(False, gen)
            self._let_go(s, handles, gen)

    def _let_go(self, session: zenoh.Session, handles: list, gen: int) -> None:
        closer = threading.Thread(target=self._dispose, args=(session, handles, gen), daemon=True,
                                  name=f"radio-{self.name}-close-{gen}")
        closer.start()
        with self._cv:
            self._closers = [t for t in self._closers if t.is_alive()] + [closer]

    def _dispose(self, session: zenoh.Session, handles: list, gen: int) -> None:
        for h in handles:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - its session may be gone already
                pass
        try:
            session.close()
        except Exception as exc:  # noqa: BLE001
            self.log.info("%s: session %d close failed: %s", self.name, gen, exc)
            return
        self.log.info("%s: session %d closed", self.name, gen)

    def begin_stop(self) -> None:
        """Stop the radio without waiting for anything: no new session opens, the open one is let
        go (closed on a thread of its own). A session being opened right now is closed by the
        radio's thread once its open returns (at most the attempt's timeout, ``CONNECT_MAX_MS``)."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._close()

    def unfinished(self, deadline: float) -> list[str]:
        """Wait until ``deadline`` (``time.monotonic()``) for the radio's thread and its closes; the
        names of those still running then (a close to a vanished peer), left to the process's end."""
        with self._cv:
            threads = [self._thread, *self._closers]
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        with self._cv:  # a session opened late, while we waited, adds its closer
            threads = [self._thread, *self._closers]
        return [t.name for t in threads if t.is_alive()]

    def close(self, timeout_s: float = 3.0) -> list[str]:
        """Stop the radio and close its sessions, waiting at most ``timeout_s`` (see ``unfinished``)."""
        end = time.monotonic() + timeout_s
        self.begin_stop()
        return self.unfinished(end)


def _warm_up(cav_id: str) -> None:
    """Run the perception, fusion and planner code once on a made-up frame before ``ready``: the
    first call loads numba's compiled kernels (hundreds of ms), which must not land on a control step."""
    from testbed.nodes.fusion import OnboardPerception, fuse, onboard_spec
    from testbed.twin.frame import GroundTruthFrame

    n = 3
    gt = GroundTruthFrame(t=0.0, frame=0, sumo_id=[f"w{i}" for i in range(n)], category=np.zeros(n, np.int8),
                          length=np.full(n, 4.5), width=np.full(n, 1.8), x=np.array([5.0, 10.0, -8.0]),
                          y=np.array([1.0, -3.0, 6.0]), yaw=np.zeros(n), v=np.full(n, 3.0), v_lon=np.full(n, 3.0),
                          v_lat=np.zeros(n))
    probe = OnboardPerception(onboard_spec(), f"{cav_id}-warm-up", np.random.default_rng(0))
    for k in range(3):
        gt.t, gt.frame = 0.1 * k, k
        fuse(probe.perceive(gt, (0.0, 0.0)), [], (0.0, 0.0), gt.t)


class Cav:
    """One CAV: its radios, its zenoh callbacks and its download thread around one ``CavLogic``."""

    def __init__(self, node: CavNode, spec: CavPlan) -> None:
        from testbed.nodes.fusion import OnboardPerception, onboard_spec

        self.node = node
        self.spec = spec
        self.id = spec.id
        self.rsu = spec.rsu
        ctx = node.ctx
        plan = ctx.plan
        self.log = ctx.log
        onboard = OnboardPerception(onboard_spec(), self.id, np.random.default_rng([spec.seed, 3]))
        _warm_up(self.id)
        self.download_thread: threading.Thread | None = None
        self.agent = None
        # closed loop: this CAV's control moves it in the world (drive: closed); the planner drives
        # outside the local range and whenever no verified agent has arrived
        self.control_pub = None
        self.ros2 = None  # its ROS 2 topics on the world session (ros2_pub.Ros2Topics), put only when watched
        self.run_t = 0.0  # the run clock of the last step (the download's states are stamped with it)
        self._mode, self._mode_steps = "", 0
        self.origin = rsu_map_origin(plan.rsus[self.rsu].intersection)  # its pose is in the RSU's frame
        planner = None
        #: the approach an agent must be trained for (None: any; ``manifest.route_problem``): the scenario's,
        #: else the closed loop's route's (an open-loop CAV without one checks the movement only)
        self.route_approach = spec.approach
        if spec.drive == "closed":
            from testbed.nodes.world_node import cav_route
            from testbed.rl.baseline import ConventionalPlanner

            route = cav_route(spec.intersection, spec.direction, spec.approach)
            planner = ConventionalPlanner(route)
            self.route_approach = route.approach
            x0, y0, h0 = route.point_at(0.0)  # warm-up: the first call builds the planner's route tables
            planner.control(BicycleState(x0, y0, h0, 5.0), np.zeros((0, 9)), 0.1)
            planner.reset()
        self.planner = planner
        self.encoding = plan.cp.encoding  # the key CP is on and how it is decoded (cp_auth.verifier_for)
        # the CAV's pose is in its RSU's frame: CP is fused into the frame whose map origin is that RSU's
        cfg = CavConfig(cav_id=self.id, rsu=self.rsu, ranges=cav_ranges(plan, self.id), max_age_s=plan.cp.max_age_s,
                        frame_origin_xy=rsu_map_origin(plan.rsus[self.rsu].intersection), agent=spec.agent,
                        range_centre=cav_range_centre(plan, self.id),
                        cp_verifier=cp_auth.verifier_for(plan, self.id, time.time()))
        self.logic = CavLogic(cfg, clock_ns=time.time_ns, timer_ns=time.perf_counter_ns, perception=onboard,
                              planner=planner, closed_loop=spec.drive == "closed")
        self.lock = threading.Lock()  # one event at a time into the logic (zenoh's, the radios' and the step's threads)
        self._live = None  # the Wi-Fi session's liveliness subscriber (re-armed by the watchdog)
        first = {role: connect_first_ms(_rtt_ms(plan, self.id, role)) for role in ("wifi", "mmwave", "cellular")}
        self.radios = {
            "wifi": Radio(f"{self.id}.wifi", spec.wifi_connect, self.log, self._on_wifi_open,
                          lowlatency=plan.cp.lowlatency, on_event=self._radio_event("wifi"),
                          connect_first_ms=first["wifi"]),
            "wifi_tcp": Radio(f"{self.id}.wifi_tcp", spec.wifi_tcp_connect, self.log,
                              on_event=self._radio_event("wifi_tcp"), connect_first_ms=first["wifi"]),
            "mmwave": Radio(f"{self.id}.mmwave", spec.mmwave_connect, self.log, on_event=self._radio_event("mmwave"),
                            connect_first_ms=first["mmwave"]),
            "cellular": Radio(f"{self.id}.cellular", spec.cellular_connect, self.log,
                              on_event=self._radio_event("cellular"), connect_first_ms=first["cellular"]),
        }
        self.radios["cellular"].want(True)  # wide-area coverage: always wanted

    @property
    def resubscribes(self) -> int:
        return self.logic.resubscribes

    def _radio_event(self, name: str):
        def on_event(is_open: bool, gen: int) -> None:
            with self.lock:
                self.logic.on_radio(name, is_open, gen)
        return on_event

    # ---- CP reception (zenoh's threads)
    def _on_wifi_open(self, session: zenoh.Session, gen: int) -> list:
        sub = session.declare_subscriber(bus.K.cp_for(self.rsu, self.encoding), lambda s: self._on_cp(s, gen))
        self._live = self._watch_alive(session, gen)
        return [sub, self._live]

    def _watch_alive(self, session: zenoh.Session, gen: int):
        """A liveliness subscriber with history: it reports the RSU's token at once if it is there."""
        return session.liveliness().declare_subscriber(bus.K.alive(self.rsu), lambda s: self._on_alive(s, gen),
                                                       history=True)

    def _rearm_alive(self) -> None:
        """Declare a fresh liveliness watch on the open Wi-Fi session (the old one is undeclared)."""
        radio = self.radios["wifi"]
        session, gen, old = radio.session, radio.gen, self._live
        if session is None:
            return
        try:
            new = self._watch_alive(session, gen)
        except zenoh.ZError as exc:
            self.log.info("liveliness watch not re-armed: %s", exc)
            return
        if radio.swap_handle(old, new):
            self._live = new
            if old is not None:
                try:
                    old.undeclare()
                except Exception:  # noqa: BLE001 - its session may be gone already
                    pass
        else:
            new.undeclare()

    def _on_alive(self, sample: zenoh.Sample, gen: int) -> None:
        with self.lock:
            line = self.logic.on_alive(sample.kind == zenoh.SampleKind.PUT, gen)
        if line:
            self.log.info("%s", line)

    def _on_cp(self, sample: zenoh.Sample, gen: int) -> None:
        t_rx = time.time_ns()
        try:
            data = sample.payload.to_bytes()
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            with self.lock:
                table, row = self.logic.on_cp(data, t_rx, gen, attachment=att)
            (self.node.cp_rx if table == "cp_rx" else self.node.cp_rejects).add(**row)
        except Exception:  # zenoh would swallow it silently
            self.log.exception("CP receive failed")

    def on_cp_direct(self, sample: zenoh.Sample) -> None:
        t_rx = time.time_ns()
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        row = self.logic.cp_direct_row(sample.payload.to_bytes(), t_rx, attachment=att)
        if row is not None:
            self.node.cp_direct.add(**row)

    # ---- capacity probe (before the drive)
    def probe(self, seconds: float, mbps: float) -> None:
        radio = self.radios["wifi"]
        got: list[tuple[int, int, int]] = []

        def on_probe(sample: zenoh.Sample) -> None:
            t = time.time_ns()
            b = sample.payload.to_bytes()
            got.append((int.from_bytes(b[0:8], "little"), int.from_bytes(b[8:16], "little"), t))

        radio.want(True)
        session = radio.wait_open(3.0)
        if session is None:
            self.log.error("probe: Wi-Fi session did not open: %s", radio.why_down)
            return
        sub = session.declare_subscriber(bus.K.probe_data(self.rsu, self.id), on_probe)
        time.sleep(0.2)
        t0 = time.time_ns()
        # its own key: the RSU bounds probes per CAV, and only this CAV's identity may ask there
        ask = f"{bus.K.probe_start(self.rsu, self.id)}?cav={self.id};seconds={seconds};mbps={mbps}"
        for reply in session.get(ask, timeout=2.0):
            if reply.ok is None:
                self.log.error("probe refused: %s", reply.err.payload.to_string())
        time.sleep(seconds + 0.5)
        sub.undeclare()
        radio.want(False)
        from testbed.nodes.rsu_node import PROBE_PAYLOAD

        table = self.node.capacity
        for seq, sent, rx in got:
            table.add(cav=self.id, rsu=self.rsu, seq=seq, send_ns=sent, recv_ns=rx, bytes=PROBE_PAYLOAD,
                      offered_mbps=mbps, probe_start_ns=t0)
        self.log.info("probe: %d messages received", len(got))

    # ---- one control step
    def step(self, pose: list, gt, run_t: float, wall_ns: int, k: int = -1) -> StepOut:
        with self.lock:
            out = self.logic.step(pose, gt, run_t, wall_ns, k)
        if out.control is not None and self.control_pub is not None:
            self.control_pub.put(json.dumps(out.control.message()).encode())
        self.run_t = run_t
        self._ros2_step(pose, run_t, out)
        for name, want in out.radios.items():
            self.radios[name].want(want)
        for line in out.log:
            self.log.info("%s", line)
        if out.resubscribe:
            self.radios["wifi"].reopen()
        elif out.rearm_liveliness:
            self._rearm_alive()
        if out.start_download:
            self.download_thread = threading.Thread(target=self._download, name=f"dl-{self.id}", daemon=True)
            self.download_thread.start()
        for table, row in out.rows:
            self.node.tables[table].add(**row)
        return out

    # ---- the ROS 2 topics (testbed.messages.ego)
    def _ros2_step(self, pose: list, run_t: float, out: StepOut) -> None:
        """Odometry every step, the control command of a closed-loop step, the mode when it changes."""
        from testbed.messages import ego

        x, y = float(pose[0]) + self.origin[0], float(pose[1]) + self.origin[1]
        self._ros2("odometry", lambda: ego.encode_odometry(run_t, self.id, x, y, float(pose[2]), float(pose[3])))
        if out.control is not None:
            c = out.control
            self._ros2("control", lambda: ego.encode_control(run_t, c.v_r, c.delta))
        # on a change, and once a second for whoever joined since (the topic is volatile, as rmw's default)
        self._mode_steps += 1
        if (out.mode != self._mode or self._mode_steps >= 10) and self._ros2(
                "mode", lambda: ego.encode_mode(out.mode)):
            self._mode, self._mode_steps = out.mode, 0

    def _ros2_download(self, state: str, agent: str = "", done: int = 0, total: int = 0, detail: str = "") -> None:
        from testbed.messages import ego

        t = self.run_t
        self._ros2("agent_download", lambda: ego.encode_download(t, state, agent, done, total, detail[:300]))

    def _ros2(self, kind: str, make) -> bool:  # noqa: ANN001
        if self.ros2 is None:
            return False
        try:
            return self.ros2.put(kind, make)
        except zenoh.ZError as exc:  # the world session is closing
            self.log.info("ROS 2 %s not put: %s", kind, exc)
            return False

    # ---- the download (its own thread)
    def _download(self) -> None:
        from pathlib import Path

        from testbed.nodes.download import INCOMPLETE, Downloader, TufRoot
        from testbed.rl.dataset import twin_traffic_side
        from testbed.rl.driver import LocalAgentDriver

        plan = self.node.ctx.plan
        prefer = plan.download.prefer
        prefix = bus.K.agents_for(self.rsu, self.id)  # its own keys (bus.access_control, nodes.limits)
        radio_of = {"mmwave": "mmwave", "wifi": "wifi_tcp", "cellular": "cellular"}
        transports = [ZenohTransport(p, self.radios[radio_of[p]].wait_open, prefix, depth=plan.download.pipeline,
                                     why_down=lambda r=self.radios[radio_of[p]]: r.why_down, client=self.id)
                      for p in prefer]
        # the request goes out once the first-choice radio has its session (association), or after
        # a second without one (then the fallbacks carry it); the wait is reported, not counted as download
        first = self.radios[radio_of[prefer[0]]]
        t_wait = time.time_ns()
        first.wait_open(1.0)
        associate_ms = (time.time_ns() - t_wait) / 1e6
        out = self.node.ctx.run_dir / "cav-agents" / self.id
        state = (Path(plan.download.state_dir) if plan.download.state_dir else self.node.ctx.run_dir / "cav-state")
        dl = Downloader(transports, TufRoot.load(plan.trust_root, plan.trust), out_dir=out,
                        route=agent_route(plan.rsus[self.rsu].twin_id, self.spec, self.route_approach),
                        state_dir=state / self.id,
                        # the world's side: an agent trained for the other side of the road is refused
                        traffic_side=twin_traffic_side(self.spec.intersection),
                        chunk_timeout_s=plan.download.chunk_timeout_s, deadline_s=plan.download.deadline_s,
                        min_rate_kbps=plan.download.min_rate_kbps or None,
                        min_rate_after_s=plan.download.min_rate_after_s)
        # the selection step: TUF metadata refreshed and verified, the target for this CAV's route chosen
        # from its signed custom metadata (or the one the scenario names, checked the same way); its time
        # is metadata_ms, and the download's latency runs from the image's request
        forced = self.spec.agent
        self._ros2_download("selecting")
        while True:  # no link delivered the metadata: try again while the CAV is in range
            sel = dl.select(None if forced == "auto" else forced, time_of_day=self.spec.time_of_day or None,
                            weather=self.spec.weather or None)
            for row in sel.chunk_log:
                self.node.download_chunks.add(**{"cav": self.id, "rsu": self.rsu, "bundle": sel.name or "",
                                                 "call": 0, **row})
            if sel.reason not in INCOMPLETE or self.node.ctx.stop.is_set() or not self.logic.in_v2i_range:
                break
            self.log.info("agent selection %s (%s): trying again", sel.reason, sel.detail)
            self.node.ctx.stop.wait(0.1)
        if not sel.ok:
            self.log.warning("no agent for this route at %s (%s: %s): staying on the onboard planner", self.rsu,
                             sel.reason, sel.detail)
            asked = "" if forced == "auto" else forced[:100]
            self.node.downloads.add(cav=self.id, rsu=self.rsu, name=sel.name or asked, ok=False,
                                    reason=sel.reason or "", detail=sel.detail[:300], calls=0,
                                    t_select_ns=sel.t_start_ns, t_request_ns=sel.t_start_ns,
                                    metadata_ms=sel.metadata_ms, entered_range_ns=self.logic.entered_ns,
                                    associate_ms=associate_ms)
            self._ros2_download("failed", sel.name or "", detail=sel.reason or "")
            self.node.ctx.emit("download", cav=self.id, ok=False, reason=sel.reason or "", ms=None, bytes=0)
            return
        name = sel.name
        self._ros2_download("downloading", name)
        attempt = 0
        while True:  # an outage of every link ends a call "incomplete": resume while the CAV is in range
            attempt += 1
            result = dl.download(name)
            for row in result.chunk_log:
                self.node.download_chunks.add(**{"cav": self.id, "rsu": self.rsu, "bundle": name, "call": attempt,
                                                 **row})
            if result.ok or not result.resumable or self.node.ctx.stop.is_set() or not self.logic.in_v2i_range:
                break
            self.log.info("download of %s incomplete (%s): resuming", name, result.detail or result.reason)
            self.node.ctx.stop.wait(0.1)
        self.node.downloads.add(
            cav=self.id, rsu=self.rsu, name=name, ok=result.ok, reason=result.reason or "",
            detail=(result.detail or "")[:300], calls=attempt, t_select_ns=sel.t_start_ns, metadata_ms=sel.metadata_ms,
            t_request_ns=result.t_first_request_ns or result.t_request_ns, t_last_byte_ns=result.t_last_byte_ns,
            t_loaded_ns=result.t_loaded_ns, bytes=result.bytes_total, image_bytes=result.image_bytes,
            latency_to_last_byte_ms=_ms(result.t_last_byte_ns, result.t_first_request_ns or result.t_request_ns),
            latency_to_loaded_ms=_ms(result.t_loaded_ns, result.t_first_request_ns or result.t_request_ns),
            rate_mbps=result.rate_mbps, retries=result.retries, failovers=result.failovers,
            failbacks=result.failbacks, refetched_chunks=result.refetched_chunks,
            chunks_resumed=result.chunks_resumed, entered_range_ns=self.logic.entered_ns, associate_ms=associate_ms,
            **{f"bytes_{k}": v for k, v in result.bytes_per_transport.items()})
        self._ros2_download("loaded" if result.ok else "failed", name, result.bytes_total, result.bytes_total,
                            "" if result.ok else result.reason or "")
        if result.ok:
            self.agent = result.agent
            driver = LocalAgentDriver(result.agent)
            driver.control(np.array([0.0, CAR_LENGTH_M, CAR_WIDTH_M, 0.0, -10.0, 1.57, 5.0, 5.0, 0.0]),
                           np.zeros((0, 9)))  # warm-up, off the control path: the first call is the slow one
            with self.lock:
                self.logic.on_agent(driver, result.t_loaded_ns)
            self.log.info("agent %s loaded (%d B, %.1f ms to last byte)", name, result.bytes_total,
                          result.latency_to_last_byte_ms or float("nan"))
        else:
            self.log.warning("agent %s refused: %s; staying on the onboard planner", name, result.reason)
        self.node.ctx.emit("download", cav=self.id, ok=result.ok, reason=result.reason or "",
                           ms=result.latency_to_last_byte_ms, bytes=result.bytes_total)

    def begin_stop(self) -> None:
        """Every radio lets go of its session at once (see ``Radio.begin_stop``)."""
        for r in self.radios.values():
            r.begin_stop()

    def download_unfinished(self, deadline: float) -> list[str]:
        """Wait until ``deadline`` for the download thread (its ``downloads`` row); its name if it still runs."""
        t = self.download_thread
        if t is None:
            return []
        t.join(timeout=max(0.0, deadline - time.monotonic()))
        return [t.name] if t.is_alive() else []

    def radios_unfinished(self, deadline: float) -> list[str]:
        """The radios' threads still running at ``deadline`` (see ``Radio.unfinished``)."""
        return [name for r in self.radios.values() for name in r.unfinished(deadline)]


class CavNode:
    def __init__(self, ctx: NodeContext, cav_ids: list[str]) -> None:
        # imported now, not when the first agent arrives: importing torch holds the GIL for
        # hundreds of ms, which would delay every CP receipt stamp of that moment
        import testbed.nodes.download
        import testbed.rl.driver  # noqa: F401

        # and the TUF path run once offline: its one-time costs (~10 ms) stay out of the first download
        ctx.log.info("TUF warm-up: %.1f ms", testbed.nodes.download.warm_up())

        self.ctx = ctx
        run = ctx.run_dir
        names = ("cp_rx", "cp_direct", "cp_rejects", "cav_state", "cp_fused", "downloads", "download_chunks",
                 "capacity")
        self.tables = {name: Table(run, name, ctx.id) for name in names}
        self.cp_rx, self.cp_direct, self.cp_rejects = self.tables["cp_rx"], self.tables["cp_direct"], \
            self.tables["cp_rejects"]
        self.cav_state, self.downloads = self.tables["cav_state"], self.tables["downloads"]
        self.download_chunks, self.capacity = self.tables["download_chunks"], self.tables["capacity"]
        self.cavs = [Cav(self, ctx.plan.cavs[c]) for c in cav_ids]
        self.truth: dict[str, object] = {}
        self.steps: queue.Queue = queue.Queue(maxsize=8)
        self.left_behind: list[str] = []  # what the stop could not wait for (see ``_stop``)

    def run(self) -> int:
        from testbed.nodes.world_node import truth_from_message

        ctx, plan = self.ctx, self.ctx.plan
        worlds, handles = [], []
        try:
            probe = plan.cp.probe_seconds
            for cav in self.cavs:
                if cav.spec.probe and probe > 0:
                    cav.probe(probe, plan.cp.probe_mbps)
            direct = None
            for cav in self.cavs:
                if cav.spec.direct_connect:
                    direct = bus.client_via(cav.spec.direct_connect, lowlatency=plan.cp.lowlatency)
                    handles.append(direct.declare_subscriber(bus.K.cp_direct(cav.rsu), cav.on_cp_direct))
            rsus = sorted({c.rsu for c in self.cavs})
            for rid in rsus:
                w = bus.client_via(plan.rsus[rid].world_connect, timeout_ms=10_000)
                worlds.append(w)

                def on_truth(sample, rid=rid):
                    self.truth[rid] = sample.payload.to_bytes()

                def on_cavs(sample, rid=rid):
                    try:
                        self.steps.put_nowait((rid, sample.payload.to_bytes()))
                    except queue.Full:
                        ctx.log.warning("control steps are falling behind: a step was dropped")

                handles.append(w.declare_subscriber(bus.K.truth(rid), on_truth))
                handles.append(w.declare_subscriber(bus.K.cavs(rid), on_cavs))
                for cav in self.cavs:
                    if cav.rsu == rid:  # its ROS 2 topics go on the world session: watched, not a radio's traffic
                        from testbed.messages.ego import CAV_TOPICS
                        from testbed.nodes.ros2_pub import Ros2Topics

                        cav.ros2 = Ros2Topics(w, cav.id, CAV_TOPICS)
                        handles += cav.ros2.handles()
                    if cav.rsu == rid and cav.planner is not None:  # drive: closed
                        cav.control_pub = w.declare_publisher(f"ldt/world/{rid}/control/{cav.id}")
                        handles.append(cav.control_pub)
            ctx.ready(cavs=[c.id for c in self.cavs])
            decoded: dict[str, tuple[int, object]] = {}
            while not ctx.stop.is_set():
                try:
                    rid, payload = self.steps.get(timeout=0.2)
                except queue.Empty:
                    continue
                meta, _ = unpack_arrays(payload)
                raw = self.truth.get(rid)
                if raw is None:
                    continue
                if decoded.get(rid, (None,))[0] is not raw:
                    decoded[rid] = (raw, truth_from_message(raw)[1])
                gt = decoded[rid][1]
                for cav in self.cavs:
                    if cav.rsu == rid and cav.id in meta["cavs"]:
                        cav.step(meta["cavs"][cav.id], gt, float(meta["run_t"]), int(meta["wall_ns"]),
                                 int(meta.get("k", -1)))
            return 0
        finally:
            self._stop(handles, worlds + ([direct] if 'direct' in locals() and direct is not None else []))

    def _stop(self, handles: list, sessions: list[zenoh.Session]) -> None:
        """The stop, within ``STOP_BUDGET_S`` whatever zenoh does: every radio lets go of its session
        at once, the download thread gets until the deadline to write its row, the tables are
        flushed and closed, and the world and mirror sessions are closed on threads of their own.
        Nothing here waits on zenoh without a bound: a close to a peer that is frozen or gone (the
        RSU whose session the CAV was re-opening) blocks ~10 s, past the orchestrator's grace.
        The tables are closed before the wait for the closes, so that their conversion does not
        come on top of it. What is still running at the deadline is named in ``self.left_behind``;
        ``main`` then ends the process without the interpreter's teardown."""
        deadline = time.monotonic() + STOP_BUDGET_S
        self.ctx.log.info("stopping: sessions let go, at most %.1f s for the closes", STOP_BUDGET_S)
        for cav in self.cavs:
            cav.begin_stop()
        for h in handles:
            try:
                h.undeclare() if hasattr(h, "undeclare") else None
            except Exception:  # noqa: BLE001
                pass
        closers = bus.start_closing(sessions)
        left = [name for cav in self.cavs for name in cav.download_unfinished(deadline)]
        for t in self.tables.values():
            t.close()
        left += [name for cav in self.cavs for name in cav.radios_unfinished(deadline)]
        self.left_behind = left + bus.still_closing(closers, deadline)


def main(ctx: NodeContext, cav_ids: list[str]) -> int:
    """Run the CAVs until told to stop; then end the process at once (``runtime.end_process``).
    Only a normal return ends this way; an exception goes up as it always did."""
    node = CavNode(ctx, cav_ids)
    end_process(ctx, node.run(), node.left_behind)
