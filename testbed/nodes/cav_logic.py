"""What a CAV decides, as a pure state machine with the clock passed in: no zenoh, no threads.

The CAV process (``cav_node``) owns the sessions, the threads and the tables; it hands every event
to one :class:`CavLogic` and carries out what comes back. Events in:

* :meth:`CavLogic.step`: a world frame (10 Hz): the CAV's pose and the ground truth;
* :meth:`CavLogic.on_cp`: a CP datagram with the receipt stamp its callback took first thing;
* :meth:`CavLogic.on_radio`: a radio's session opened or closed (each Wi-Fi session has a
  generation number; an event of an older session is ignored);
* :meth:`CavLogic.on_alive`: the RSU's liveliness token seen (PUT) or gone (DELETE);
* :meth:`CavLogic.on_agent`: the download verified and loaded an agent (its driver).

What comes out of a step (:class:`StepOut`): the control command ``(v_r, delta, mode)``, which
radios want their session open, "start the download now", "re-subscribe CP now" (open a fresh
Wi-Fi session), "re-arm the liveliness watch now", and the rows for ``cav_state`` and
``cp_fused``. :meth:`on_cp` gives the ``cp_rx`` or ``cp_rejects`` row.

The decisions, as the CAV has always made them:

* **Range**: each radio follows its own link's range (``RADIO_LINK``) by the one range rule
  ``testbed.net.range.in_range``; CP is subscribed while in the Wi-Fi range; the download starts
  once, on entering the first of the Wi-Fi and mmWave ranges (the V2I range), unless the
  scenario says ``agent: none``.
* **CP acceptance** (:mod:`testbed.nodes.cp_auth`, ``cfg.cp_verifier``): a datagram becomes a
  ``cp_rx`` row only if it is signed by the certificate of the CAV's own RSU (``security.cp:
  signed``), verifies over its exact bytes, was generated inside the freshness window of the
  CAV's clock, is plausible and has a new sequence number; otherwise it is a ``cp_rejects`` row
  with the first reason that failed (:data:`cp_auth.REJECT_REASONS`), counted in
  :attr:`CavLogic.rejects`, and it touches nothing else: not the newest CP, not the watchdog.
* **CP freshness**, judged by generation time (the header's ``send_time_ns``, the RSU's clock),
  not by receipt: the newest accepted message is fresh while it was generated at most
  ``max_age_s`` (+ the verifier's skew) ago; fusion drops messages perceived longer ago than
  ``max_age_s`` too, or later than the CAV's frame (``fusion``). ``cav_state.cp_state`` says
  what the stream is: ``none`` (nothing accepted yet), ``stale`` (the newest is too old: the
  stream stopped), ``empty`` (fresh, with no object) or ``fresh``; ``truth_in_cp_range`` counts
  the ground-truth objects (not the ego) inside the RSU's sensor range, so that an empty stream
  while the RSU had objects to see shows in the KPIs (``runs.measure``).
* **Mode**: ``local`` (the downloaded agent drives) inside the 15 m local range (around
  ``range_centre``: the junction centre by default, as the world's pass) with a verified agent and
  fresh CP; ``conventional`` (the onboard planner) otherwise.
* **Fusion in the CAV's frame**: the CAV's pose and its onboard objects are in its RSU's frame
  (the RSU at (0, 0)); CP objects are moved into that frame, whose map origin is
  ``frame_origin_xy`` (the CAV's RSU's map position), from the frame their message's header
  names. Fusing without it put every CP object ``|origin|`` away (12.7 m at intersection 1).

**The CP watchdog** (re-subscription): zenoh sends its declarations over the transport it has,
best effort on plain ``udp/``: a lost one leaves a session deaf for good, and a session whose
peer was frozen (SIGSTOP) past the 1 s lease loses its transport and its declarations. So while
the CAV is in the Wi-Fi range with a session open and no CP has come for a while, counted from
the newest of (the last CP receipt, the session's opening, the RSU's coming back alive):

* the RSU is alive: the Wi-Fi session is re-opened (a fresh session declares the CP
  subscriber and the liveliness watch again) after ``resubscribe_s`` (0.35 s: 3.5 CP periods)
  when no CP came on this session yet, after ``silence_s`` (1 s: 10 periods, longer than a loss
  burst or a stall of the CAV itself) when CP came and then stopped; each further silent try
  doubles the wait, up to ``resubscribe_max_s``; a CP receipt or the RSU coming back resets it;
* the RSU is gone (its liveliness token deleted): the liveliness watch is re-armed every
  ``rearm_s`` (a fresh liveliness subscriber with history, which reports the token at once if
  the RSU is back), and the session re-opened every ``dead_reopen_s`` (a session whose
  transport died cannot hear the token either). Once the RSU is alive again and CP stays
  away for ``resubscribe_s``, the session is re-opened.

So CP comes back within about ``dead_reopen_s + resubscribe_s`` of the RSU resuming, whatever
happened to the session meanwhile.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from testbed.net.range import in_range
from testbed.nodes import cp_auth
from testbed.nodes import cp_message as cpm
from testbed.nodes.fusion import SOURCE_ONBOARD, SOURCES, FusedObjects, fuse
from testbed.rl.kinematics import BicycleState
from testbed.twin.frame import GroundTruthFrame, PerceivedFrame

__all__ = [
    "LOCAL_RANGE_M", "RESUBSCRIBE_S", "SILENCE_S", "RESUBSCRIBE_MAX_S", "REARM_S", "DEAD_REOPEN_S", "V2I_LINKS",
    "RADIO_LINK", "CAR_LENGTH_M", "CAR_WIDTH_M", "CP_STATES", "CavConfig", "Control", "StepOut", "CavLogic",
    "radio_wants", "ego_state",
]

LOCAL_RANGE_M = 15.0  # the paper's local driving range
RESUBSCRIBE_S = 0.35  # 3.5 CP periods (10 Hz) without CP while the RSU is alive: the session is deaf
SILENCE_S = 1.0  # CP came on this session, then none for 10 periods while the RSU is alive: deaf again
RESUBSCRIBE_MAX_S = 2.8  # the doubling wait between silent re-subscriptions stops here
REARM_S = 0.5  # the RSU is gone: its liveliness watch is re-armed this often
DEAD_REOPEN_S = 2.0  # the RSU is gone: the Wi-Fi session is re-opened this often
CAR_LENGTH_M, CAR_WIDTH_M = 4.5, 1.8
CONTROL_DT_S = 0.1  # one world frame

#: the V2I links of a CAV (towards its RSU) whose range its radios follow; cellular has none
V2I_LINKS = ("wifi", "mmwave")
#: which link's range each range-following radio obeys
RADIO_LINK = {"wifi": "wifi", "wifi_tcp": "wifi", "mmwave": "mmwave"}
RADIOS = ("wifi", "wifi_tcp", "mmwave", "cellular")
#: ``cav_state.cp_state``: what the accepted CP stream is at a step (module docstring)
CP_STATES = ("none", "stale", "empty", "fresh")


def radio_wants(distance_m: float, ranges: Mapping[str, float | None]) -> dict[str, bool]:
    """Which range-following radios want their session open at ``distance_m`` from the RSU: each
    follows its own link's range (``RADIO_LINK``), by the one range rule. (Cellular, wide area, is
    always wanted: :meth:`CavLogic.step` adds it.)"""
    return {radio: in_range(distance_m, ranges[link]) for radio, link in RADIO_LINK.items()}


def ego_state(x: float, y: float, yaw: float, v: float) -> np.ndarray:
    """The ego's object state ``[c, l, w, x, y, theta, v, v_lon, v_lat]`` (a car; RSU frame)."""
    return np.array([0.0, CAR_LENGTH_M, CAR_WIDTH_M, x, y, yaw, v, v, 0.0])


class Perception(Protocol):
    def perceive(self, gt: GroundTruthFrame, ego_xy: tuple[float, float]) -> PerceivedFrame: ...


class Driver(Protocol):
    """The downloaded agent: ``control(ego_state, objects) -> (v_r, delta)``."""

    def control(self, ego: np.ndarray, objects: np.ndarray) -> tuple[float, float]: ...


class Planner(Protocol):
    """The onboard (conventional) planner."""

    def control(self, ego: BicycleState, objects: np.ndarray | None, dt: float = 0.1) -> tuple[float, float]: ...


@dataclass(frozen=True)
class CavConfig:
    """What one CAV's decisions depend on (from the plan)."""

    cav_id: str
    rsu: str
    ranges: Mapping[str, float | None]
    """The range (m) of the CAV's Wi-Fi and mmWave links (None: that link is always in range)."""
    max_age_s: float
    """CP older than this is stale (``cp.max_age_s``)."""
    frame_origin_xy: tuple[float, float]
    """The map position (m) of the CAV's frame origin: its RSU's position (the pose is RSU frame)."""
    agent: str = "auto"
    """``auto`` (the RSU picks), ``none`` (no download: the planner throughout) or a bundle name."""
    local_range_m: float = LOCAL_RANGE_M
    range_centre: tuple[float, float] = (0.0, 0.0)
    """The centre of the local driving range, RSU frame (m): the node sets the world's
    (``testbed.rl.env.range_centre`` of the drive's ``range_reference``: the junction centre by
    default), so that the mode switch and the world's pass agree; (0, 0) is the RSU."""
    resubscribe_s: float = RESUBSCRIBE_S
    silence_s: float = SILENCE_S
    resubscribe_max_s: float = RESUBSCRIBE_MAX_S
    rearm_s: float = REARM_S
    dead_reopen_s: float = DEAD_REOPEN_S
    record_fused: bool = True
    """Write ``cp_fused`` rows (the fused CP objects against the ground truth) every step."""
    cp_verifier: cp_auth.CpVerifier | None = None
    """Accepts or rejects each CP datagram (``cp_auth``; the node builds it from the plan: signed,
    the RSU's certificate, its origin and range). None: an unsigned verifier of ``rsu`` with the
    default windows and no origin or range check (tests of the other decisions)."""


@dataclass(frozen=True)
class Control:
    """One control command."""

    frame: int
    v_r: float
    """Rear-axle speed (m/s)."""
    delta: float
    """Steering angle (rad)."""
    mode: str
    """``local`` or ``conventional``."""
    sent_ns: int
    """Stamped when the step produced it (the clock): the adapter puts it at once."""

    def message(self) -> dict:
        return {"frame": self.frame, "v_r": float(self.v_r), "delta": float(self.delta), "mode": self.mode,
                "sent_ns": self.sent_ns}


@dataclass
class StepOut:
    """What one control step asks the process to do."""

    mode: str
    control: Control | None
    """The command to put on the world bus (None: no planner and no agent drove this step)."""
    radios: dict[str, bool]
    """Which radios want their session open."""
    start_download: bool = False
    resubscribe: bool = False
    """Open a fresh Wi-Fi session (the CP subscriber and the liveliness watch again)."""
    rearm_liveliness: bool = False
    """Declare a fresh liveliness subscriber (with history) on the open Wi-Fi session."""
    rows: list[tuple[str, dict]] = field(default_factory=list)
    """(table, row) to write."""
    log: list[str] = field(default_factory=list)
    """Lines for the node's log (info)."""
    fused: FusedObjects | None = None


class CavLogic:
    """One CAV's decisions. ``clock_ns``: the wall clock (``time.time_ns`` in the process, a fake in
    tests); ``timer_ns``: a monotonic clock for the inference and planner times."""

    def __init__(self, cfg: CavConfig, *, clock_ns: Callable[[], int], timer_ns: Callable[[], int],
                 perception: Perception, planner: Planner | None = None, closed_loop: bool = False) -> None:
        self.cfg = cfg
        self.clock_ns = clock_ns
        self.timer_ns = timer_ns
        self.perception = perception
        self.planner = planner
        self.closed_loop = closed_loop
        self.verifier = cfg.cp_verifier if cfg.cp_verifier is not None else \
            cp_auth.CpVerifier(cp_auth.VerifierConfig(rsu=cfg.rsu, signed=False))
        vc = self.verifier.cfg
        # fresh: generated at most max_age ago on the CAV's clock, the RSU's clock allowed its skew
        self.max_age_ns = int(round((cfg.max_age_s + vc.skew_s) * 1e9))
        self._truth_r2 = None if vc.range_m is None else vc.range_m ** 2
        #: CP datagrams rejected so far, by reason (each is a cp_rejects row too)
        self.rejects: Counter[str] = Counter()
        self._run_clock: tuple[int, float] | None = None  # (wall_ns, t) of the last world frame
        self.driver: Driver | None = None
        self.agent_loaded_ns: int | None = None
        self.pose: tuple | None = None
        self.last_cp: tuple[cpm.CpMessage, int] | None = None
        self.entered_ns: int | None = None
        self.download_started = False
        self.in_range = False  # inside the Wi-Fi link's range (CP)
        self.in_v2i_range = False  # inside the Wi-Fi or the mmWave link's range (the download)
        self.radio_open = {r: False for r in RADIOS}
        self.rsu_alive = True
        self.resubscribes = 0
        self.rearms = 0
        # the Wi-Fi session the watchdog watches
        self.wifi_gen = 0  # generation of the open Wi-Fi session (0: none yet)
        self._wifi_opened_ns = 0
        self._reopen_asked = False  # a re-subscription is under way: wait for the next session
        self._last_rx_ns = 0  # the newest CP receipt of the current session
        self._alive_since_ns = 0
        self._silent_tries = 0
        self._last_rearm_ns = 0
        self._last_reopen_ns = 0

    # ---- events
    def on_radio(self, radio: str, is_open: bool, gen: int = 0) -> None:
        """A radio's session opened (``gen``: its generation, for the Wi-Fi radio) or closed."""
        if radio not in self.radio_open:
            raise ValueError(f"unknown radio {radio!r}; radios: {', '.join(RADIOS)}")
        if radio == "wifi" and gen and gen < self.wifi_gen:
            return  # an older session's late event
        self.radio_open[radio] = is_open
        if radio == "wifi" and is_open:
            self.wifi_gen = gen or self.wifi_gen + 1
            self._wifi_opened_ns = self.clock_ns()
            self._reopen_asked = False
            self._last_rx_ns = 0

    def on_alive(self, alive: bool, gen: int = 0) -> str | None:
        """The RSU's liveliness token seen (True) or gone; returns a log line when it changed."""
        if gen and gen < self.wifi_gen:
            return None
        was, self.rsu_alive = self.rsu_alive, alive
        if alive and not was:
            self._alive_since_ns = self.clock_ns()
            self._silent_tries = 0
        return None if was == alive else f"RSU {self.cfg.rsu} liveliness: {'alive' if alive else 'gone'}"

    def on_cp(self, data: bytes, recv_ns: int, gen: int = 0, attachment: bytes | None = None) -> tuple[str, dict]:
        """One CP datagram received at ``recv_ns`` (``attachment``: the sample's, for ``cp.encoding``
        ros2 and cpm): the ``cp_rx`` row of an accepted message, or the ``cp_rejects`` row of one the
        verifier refused (dropped, counted by its reason). Only an accepted message becomes the newest
        CP and feeds the watchdog. ``bytes``: payload and attachment, what the link carried."""
        c = self.cfg
        t0 = self.timer_ns()
        size = len(data) + (len(attachment) if attachment is not None else 0)
        try:
            msg = self.verifier.check(data, recv_ns, self.run_t_at(recv_ns), attachment=attachment)
        except cp_auth.CpRejected as exc:
            self.rejects[exc.reason] += 1
            return "cp_rejects", {"cav": c.cav_id, "rsu": c.rsu, "recv_ns": recv_ns, "bytes": size,
                                  "reason": exc.reason, "detail": str(exc)[:200]}
        check_ms = (self.timer_ns() - t0) / 1e6  # the CAV's checks: after the receipt, before any use
        if not gen or gen >= self.wifi_gen:
            self._last_rx_ns = max(self._last_rx_ns, recv_ns)
            self._silent_tries = 0
        if self.last_cp is None or msg.send_time_ns >= self.last_cp[0].send_time_ns:
            self.last_cp = (msg, recv_ns)  # the newest by generation: a late one does not replace it
        d = math.hypot(self.pose[0], self.pose[1]) if self.pose else None
        return "cp_rx", {"cav": c.cav_id, "rsu": c.rsu, "seq": msg.seq, "frame": msg.frame,
                         "send_ns": msg.send_time_ns, "recv_ns": recv_ns,
                         "latency_ms": (recv_ns - msg.send_time_ns) / 1e6, "bytes": size,
                         "objects": len(msg), "distance_m": d, "check_ms": check_ms}

    def run_t_at(self, wall_ns: int) -> float | None:
        """The run time (s, the twin's clock, as ``CpMessage.t``) at ``wall_ns`` on this CAV's clock,
        from its last world frame (None before the first)."""
        if self._run_clock is None:
            return None
        w, t = self._run_clock
        return t + (wall_ns - w) / 1e9

    def cp_direct_row(self, data: bytes, recv_ns: int, attachment: bytes | None = None) -> dict | None:
        """The ``cp_direct`` row of a message over the direct path (None: it does not decode, or is not
        signed by the CAV's RSU; the direct path only measures, so no freshness or replay state)."""
        msg = self.verifier.check_signed_only(data, recv_ns, attachment=attachment)
        if msg is None:
            return None
        size = len(data) + (len(attachment) if attachment is not None else 0)
        return {"cav": self.cfg.cav_id, "rsu": self.cfg.rsu, "seq": msg.seq, "send_ns": msg.send_time_ns,
                "recv_ns": recv_ns, "latency_ms": (recv_ns - msg.send_time_ns) / 1e6, "bytes": size}

    def on_agent(self, driver: Driver, loaded_ns: int | None) -> None:
        """The download verified and loaded an agent: it may drive from the next step on."""
        self.driver = driver
        self.agent_loaded_ns = loaded_ns

    # ---- the watchdog
    def _watch(self, now: int, out: StepOut) -> None:
        c = self.cfg
        if not (self.in_range and self.radio_open["wifi"]) or self._reopen_asked:
            return
        quiet_since = max(self._last_rx_ns, self._wifi_opened_ns, self._alive_since_ns)
        silence_s = (now - quiet_since) / 1e9
        if self.rsu_alive:
            base_s = c.resubscribe_s if not self._last_rx_ns else c.silence_s
            wait_s = min(base_s * 2.0 ** self._silent_tries, c.resubscribe_max_s)
            if silence_s >= wait_s:
                self._silent_tries += 1
                self._reopen(now, out, f"no CP for {silence_s:.2f} s with {c.rsu} alive")
            return
        if silence_s >= c.dead_reopen_s:
            self._reopen(now, out, f"{c.rsu} gone and no CP for {silence_s:.2f} s")
        elif (now - max(self._last_rearm_ns, quiet_since)) / 1e9 >= c.rearm_s:
            self._last_rearm_ns = now
            self.rearms += 1
            out.rearm_liveliness = True

    def _reopen(self, now: int, out: StepOut, why: str) -> None:
        self._reopen_asked = True
        self._last_reopen_ns = now
        self.resubscribes += 1
        out.resubscribe = True
        out.log.append(f"{why}: Wi-Fi session re-opened ({self.resubscribes})")

    # ---- one control step
    def step(self, pose: tuple | list, gt: GroundTruthFrame, run_t: float, wall_ns: int, k: int = -1) -> StepOut:
        """One world frame: ``pose`` = (x, y, yaw, v, driving) in the RSU frame, ``gt`` every object
        (RSU frame), ``run_t`` / ``wall_ns`` / ``k`` the frame's drive time, stamp and number."""
        c = self.cfg
        x, y, yaw, v, driving = pose
        self.pose = tuple(pose)
        d = math.hypot(x, y)
        wants = radio_wants(d, c.ranges)
        self.in_range = wants["wifi"]
        self.in_v2i_range = wants["wifi"] or wants["mmwave"]
        out = StepOut(mode="conventional", control=None, radios={**wants, "cellular": True})
        if self.in_v2i_range and self.entered_ns is None:
            self.entered_ns = wall_ns
            out.log.append(f"entered the V2I range of {c.rsu} at {d:.1f} m")
            if c.agent == "none":
                out.log.append("agent: none (the scenario's choice): the conventional planner throughout")
            else:
                out.start_download = self.download_started = True
        now = self.clock_ns()
        self._run_clock = (int(wall_ns), float(gt.t))
        self._watch(now, out)
        onboard = self.perception.perceive(gt, (x, y))
        last = self.last_cp
        cp_age_ms = (now - last[0].send_time_ns) / 1e6 if last else None  # since its generation
        fresh = last is not None and now - last[0].send_time_ns <= self.max_age_ns
        cp_state = "none" if last is None else "stale" if not fresh else "empty" if not len(last[0]) else "fresh"
        fused = fuse(onboard, [last[0]] if fresh else [], (x, y), gt.t, max_age_s=c.max_age_s,
                     origin_xy=c.frame_origin_xy)
        out.fused = fused
        in_local = math.hypot(x - c.range_centre[0], y - c.range_centre[1]) <= c.local_range_m
        mode = "local" if (in_local and self.driver is not None and fresh) else "conventional"
        infer_ms = control_ms = None
        v_r = delta = None
        if mode == "local":
            t0 = self.timer_ns()
            v_r, delta = self.driver.control(ego_state(x, y, yaw, v), fused.states)
            infer_ms = (self.timer_ns() - t0) / 1e6
        elif self.planner is not None:
            t0 = self.timer_ns()
            v_r, delta = self.planner.control(BicycleState(x, y, yaw, v), fused.states, CONTROL_DT_S)
            control_ms = (self.timer_ns() - t0) / 1e6
        out.mode = mode
        control_latency_ms = None
        if self.closed_loop and v_r is not None:
            sent = self.clock_ns()
            out.control = Control(frame=k, v_r=float(v_r), delta=float(delta), mode=mode, sent_ns=sent)
            control_latency_ms = (sent - wall_ns) / 1e6  # from the world's frame to this step's control
        out.rows.append(("cav_state", {
            "cav": c.cav_id, "rsu": c.rsu, "run_t": run_t, "wall_ns": wall_ns, "x": x, "y": y, "yaw": yaw, "v": v,
            "driving": bool(driving), "distance_m": d, "in_range": self.in_range,
            "wifi_open": self.radio_open["wifi"], "mmwave_open": self.radio_open["mmwave"], "cp_age_ms": cp_age_ms,
            "cp_fresh": fresh, "cp_state": cp_state, "truth_in_cp_range": self._truth_in_range(gt),
            "rsu_alive": self.rsu_alive, "resubscribes": self.resubscribes,
            "n_onboard": fused.n_onboard, "n_cp": fused.n_cp, "n_matched": fused.n_matched,
            "n_cp_only": fused.n_cp_only, "agent_loaded": self.driver is not None, "in_local_range": in_local,
            "mode": mode, "inference_ms": infer_ms, "planner_ms": control_ms, "closed_loop": self.closed_loop,
            "k": k, "control_latency_ms": control_latency_ms}))
        if c.record_fused:
            out.rows += [("cp_fused", r) for r in self.fused_rows(fused, gt, (x, y), k, wall_ns)]
        return out

    def _truth_in_range(self, gt: GroundTruthFrame) -> int | None:
        """Ground-truth objects other than the ego inside the RSU's sensor range (None: range unknown)."""
        if self._truth_r2 is None:
            return None
        gx, gy = np.asarray(gt.x, dtype=float), np.asarray(gt.y, dtype=float)
        inside = gx * gx + gy * gy <= self._truth_r2
        return int(inside.sum()) - sum(1 for i, s in enumerate(gt.sumo_id) if s == self.cfg.cav_id and inside[i])

    def fused_rows(self, fused: FusedObjects, gt: GroundTruthFrame, ego_xy: tuple[float, float], k: int,
                   wall_ns: int) -> list[dict]:
        """One ``cp_fused`` row per fused object that CP gave or confirmed: where it is (CAV frame),
        how far the ego is, and how far the nearest ground-truth object other than the ego is (the
        fusion's error, which holds the CP frame bug to account)."""
        keep = np.flatnonzero(fused.source != SOURCE_ONBOARD)
        if not len(keep):
            return []
        ids = list(gt.sumo_id)
        others = np.array([i for i, s in enumerate(ids) if s != self.cfg.cav_id], dtype=np.intp)
        gx, gy = np.asarray(gt.x, dtype=float)[others], np.asarray(gt.y, dtype=float)[others]
        rows = []
        for j in keep.tolist():
            fx, fy = float(fused.states[j, 3]), float(fused.states[j, 4])
            if len(others):
                dist = np.hypot(gx - fx, gy - fy)
                n = int(np.argmin(dist))
                err, near = float(dist[n]), ids[int(others[n])]
            else:
                err, near = None, ""
            rows.append({"cav": self.cfg.cav_id, "rsu": self.cfg.rsu, "k": k, "wall_ns": wall_ns,
                         "source": SOURCES[int(fused.source[j])], "object_id": int(fused.object_id[j]),
                         "from_rsu": int(fused.rsu_id[j]), "x": fx, "y": fy,
                         "ego_distance_m": float(math.hypot(fx - ego_xy[0], fy - ego_xy[1])),
                         "gt_error_m": err, "gt_nearest": near})
        return rows
