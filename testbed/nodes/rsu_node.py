"""The RSU process: perceives its twin, publishes CP over Wi-Fi, serves agent bundles.

Sessions: a client on the world bus (ground truth in), and one peer session
that CAVs reach through their link relays. The peer listens on explicit
endpoints only: ``cp_listen`` (``udp/``: CP, best effort, what the Wi-Fi
relay targets), ``agents_listen`` (``tcp/``: downloads through the mmWave or
Wi-Fi TCP relays), ``quic_listen`` (``udp/...?rel=1``, when the scenario's
download transport is QUIC) and ``direct_listen`` (``tcp/``: the unemulated
path that measures the middleware's own cost); it connects to the cloud's
router through this RSU's backhaul relay. If the cloud is unreachable, the RSU
keeps serving what it has.

Each frame (10 Hz, driven by the world's ground truth): ``RsuPerception``
(range, occlusion, misses, noise, tracking) -> ``cp_message`` -> put on
``ldt/rsu/<id>/cp`` (congestion control DROP, best effort, express: one
datagram per message, like ROS 2 over UDP; ``cp.encoding: ros2``: on rmw_zenoh's key
``K.cp_ros2`` with its attachment and liveliness tokens, ``cpm``: an ETSI CPM with the
attachment, both ``rsu_logic.publisher_identity``), stamped with ``time.time_ns()``
right before the put; ``tables/cp_tx`` gets one row per message. What goes out (sequence
numbers, the frame origin, the low-latency size limit: a frame over it is refused, counted by
reason in ``cp_tx`` and logged, never dropped silently) is ``rsu_logic.RsuLogic``, a pure state
machine; this process moves the messages.

Its own stall (``rsu_logic.StallWatch``): each turn of the main loop ticks the watch with
``time.monotonic()`` and whether a SIGCONT came since the last turn; a jump larger than zenoh's
lease is a stall its peers saw, logged and written to ``tables/rsu_stalls``. After one that was a
freeze the process re-executes itself (``os.execve`` of its own command line: same pid, stdin,
stdout and log files; every zenoh socket is close-on-exec, so the endpoints are free at once):
its tables are flushed, not closed (the new life appends to them), the orchestrator is told
(``restart`` event, then ``ready`` again) and the state that must go on goes across in
``rsu_logic.Resume`` (rsu_logic's docstring says why a rebuild in the process does not do).

What a client may ask of the capacity probe and the agents queryable is bounded
(``testbed.nodes.limits``, the scenario's ``security.limits``): probes and queries in progress per
client, a rate, a probe's seconds and Mbit/s. Each of the RSU's CAVs asks on keys of its own
(``bus.K.probe_start``, ``bus.K.agents_for``: one queryable per CAV, ``declare_services``), which on
the closed bus only that CAV's identity may query (``bus.access_control``): the key is the client,
and each CAV has its own slots and rate, which no other CAV's credentials can use up. On the open
bus, where any key can be asked, the bounds also hold in total. One past them gets an error reply at once
and is counted in ``tables/rsu_refused``. A probe's sender paces itself by 0.25 ms slots (no busy wait:
it leaves the GIL to the CP loop) and ends at its deadline or at the node's stop, which waits for it.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from testbed.bundles.store import AgentStore
from testbed.nodes import bus, cp_auth, pki
from testbed.nodes.limits import ProbeRequest, Refused, RsuServices, Ticket, probe_due
from testbed.nodes.rsu_logic import (
    RESUME_ENV,
    Resume,
    RsuConfig,
    RsuLogic,
    Stall,
    StallWatch,
    publisher_identity,
    rsu_map_origin,
)
from testbed.nodes.runtime import STOP_BUDGET_S, NodeContext, end_process
from testbed.nodes.world_node import truth_from_message
from testbed.runs.tables import Table

PROBE_PAYLOAD = 1200  # bytes per probe message: one Wi-Fi MTU-sized datagram with zenoh's header
PROBE_SLOT_S = 0.00025  # the probe sender's slot: it puts the messages due (~2 at 60 Mbit/s), then sleeps
REFUSED_EVERY_S = 1.0  # rsu_refused rows: at most one per service, client and reason this often


def source_id(query: zenoh.Query) -> str | None:
    """The session id a query says it comes from (None: it says nothing, zenoh's default)."""
    try:
        info = query.source_info
        return None if info is None else str(info.source_id.zid)
    except Exception:  # noqa: BLE001 - an unstable API of zenoh's: no id rather than no answer
        return None


def answer_agents(store, query: zenoh.Query, prefix: str) -> tuple[str, int, str | None]:
    """Reply to one query under ``prefix`` (``ldt/rsu/<id>/agents/``) from ``store`` (an
    ``AgentStore``): ``select?...`` names the agent for a route, anything else is a store path.
    Returns (path, bytes replied, error or None); a bad query gets an error reply, never raises."""
    key = str(query.key_expr)
    path = key[len(prefix):] if key.startswith(prefix) else ""
    try:
        if path == "select":
            p = query.parameters
            name = store.select(p.get("intersection") or "", p.get("direction") or "",
                                p.get("time_of_day") or None, p.get("weather") or None)
            data = (name or "").encode()
        else:
            data = store.answer(path)
        query.reply(query.key_expr, data)
        return path, len(data), None
    except Exception as exc:  # noqa: BLE001 - a bad query gets an error reply, never kills the RSU
        query.reply_err(str(exc))
        return path, 0, str(exc)


class RsuNode:
    def __init__(self, ctx: NodeContext) -> None:
        #: what was still closing at the stop's deadline (``runtime.end_process`` names it)
        self.left_behind: list[str] = []
        from testbed.twin.perception import RsuPerception
        from testbed.twin.traffic import load_twin_profile
        from testbed.twin.world import resolve_intersection

        self.ctx = ctx
        plan = ctx.plan
        self.spec = plan.rsus[ctx.id]
        self.numeric_id = self.spec.numeric_id
        profile = load_twin_profile(resolve_intersection(self.spec.intersection))
        self.origin = rsu_map_origin(self.spec.intersection)
        if self.spec.traffic == "replay":  # the replayed log already is an RSU's perception: passed through
            from testbed.twin.replay import ReplayPerception

            self.perception = ReplayPerception(ctx.id, profile.perception.sensor_range_m)
        else:
            self.perception = RsuPerception(profile.perception, ctx.id, np.random.default_rng([self.spec.seed, 7]))
        self.lowlatency = plan.cp.lowlatency
        # an earlier life of this process re-executed itself after a freeze: go on from its state
        resumed = os.environ.pop(RESUME_ENV, None)
        self.resume = Resume.from_json(resumed) if resumed is not None else None
        self.logic = RsuLogic(RsuConfig(numeric_id=self.numeric_id, origin_xy=self.origin, cp_mode=plan.cp.mode,
                                        raw_points=plan.cp.raw_points, lowlatency=plan.cp.lowlatency,
                                        max_bytes=bus.LOWLATENCY_MAX_BYTES, direct_mirror=plan.cp.direct_mirror,
                                        signer=cp_auth.signer_for(plan, ctx.id), encoding=plan.cp.encoding),
                              np.random.default_rng([self.spec.seed, 8]), resume=self.resume)
        self.store = AgentStore(self.spec.store, chunk_size=plan.download.chunk_kib * 1024)
        self.cp_tx = Table(ctx.run_dir, "cp_tx", ctx.id)
        self.served = Table(ctx.run_dir, "agent_served", ctx.id)
        self.stalls = Table(ctx.run_dir, "rsu_stalls", ctx.id)
        self.refusals = Table(ctx.run_dir, "rsu_refused", ctx.id)
        #: the CAVs this RSU serves, each on keys of its own (``declare_services``)
        self.cav_ids = tuple(sorted(c.id for c in plan.cavs.values() if c.rsu == ctx.id))
        self.services = RsuServices(plan.limits, time.monotonic(), clients=self.cav_ids,
                                    shared=plan.bus.mode != "closed")
        self.probes: list[threading.Thread] = []
        self._probe_stop = threading.Event()
        self._probes_lock = threading.Lock()
        self._refused_at = time.monotonic()
        self.frames: queue.Queue = queue.Queue(maxsize=4)

    # ---- zenoh callbacks (zenoh's threads: keep them short)
    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            self.frames.put_nowait(sample.payload.to_bytes())
        except queue.Full:  # perception is behind: drop the oldest, keep the newest
            try:
                self.frames.get_nowait()
            except queue.Empty:
                pass
            self.frames.put_nowait(sample.payload.to_bytes())

    def declare_services(self, session: zenoh.Session) -> list[zenoh.Queryable]:
        """The agents and probe queryables on ``session``: one of each per CAV of this RSU, on that
        CAV's own keys, so that the key a query reached names its client (``nodes.limits``)."""
        out = []
        for cav in self.cav_ids:
            out.append(session.declare_queryable(bus.K.agents_for(self.ctx.id, cav) + "/**",
                                                 lambda q, cav=cav: self._on_agents(q, cav)))
            out.append(session.declare_queryable(bus.K.probe_start(self.ctx.id, cav),
                                                 lambda q, cav=cav: self._on_probe(q, cav)))
        return out

    def _on_agents(self, query: zenoh.Query, cav: str | None = None) -> None:
        """One agents query; ``cav``: the CAV whose key it reached (None: a query under ``K.agents``
        that names its client itself, as outside a run)."""
        t_ns = time.time_ns()
        ticket = self.services.admit_query(query.parameters, source_id(query), time.monotonic(), cav=cav)
        if isinstance(ticket, Refused):
            query.reply_err(ticket.message())
            return
        prefix = (bus.K.agents(self.ctx.id) if cav is None else bus.K.agents_for(self.ctx.id, cav)) + "/"
        try:
            path, nbytes, error = answer_agents(self.store, query, prefix)
        finally:
            self.services.agents.release(ticket)
        self.served.add(t_ns=t_ns, path=path, bytes=nbytes, ok=error is None, error=(error or "")[:200])

    def _on_probe(self, query: zenoh.Query, cav: str | None = None) -> None:
        """One probe query; ``cav``: the CAV whose key it reached, the probe's only possible target."""
        got = self.services.admit_probe(query.parameters, time.monotonic(), cav=cav)
        if isinstance(got, Refused):
            query.reply_err(got.message())
            return
        req, ticket = got
        try:
            thread = threading.Thread(target=self._probe, args=(req, ticket), daemon=True, name=f"probe-{req.cav}")
            with self._probes_lock:
                self.probes = [t for t in self.probes if t.is_alive()] + [thread]
            thread.start()
        except BaseException:
            self.services.probe.release(ticket)
            raise
        query.reply(query.key_expr, f"ok seconds={req.seconds:g} mbps={req.mbps:g}".encode())

    def _probe(self, req: ProbeRequest, ticket: Ticket) -> None:
        """A saturating flow towards one CAV: PROBE_PAYLOAD-byte messages at ``req.mbps`` offered,
        put as they fall due each PROBE_SLOT_S; it ends at ``req.seconds`` or the node's stop."""
        try:
            pub = bus.datagram_publisher(self.session, bus.K.probe_data(self.ctx.id, req.cav))
            gap = PROBE_PAYLOAD * 8 / (req.mbps * 1e6)
            n = int(req.seconds / gap)
            body = bytearray(PROBE_PAYLOAD)
            t0 = time.perf_counter()
            deadline = t0 + req.seconds
            sent = 0
            try:
                while sent < n and not (self._probe_stop.is_set() or self.ctx.stop.is_set()):
                    now = time.perf_counter()
                    if now >= deadline:
                        break
                    for i in range(sent, probe_due(now - t0, gap, n)):
                        body[0:8] = i.to_bytes(8, "little")
                        body[8:16] = time.time_ns().to_bytes(8, "little")
                        pub.put(bytes(body))
                        sent += 1
                    self._probe_stop.wait(PROBE_SLOT_S)
            finally:
                pub.undeclare()
            self.ctx.log.info("probe to %s: %d messages of %d B in %.2f s (offered %.1f Mbps)", req.cav, sent,
                              PROBE_PAYLOAD, time.perf_counter() - t0, req.mbps)
        except zenoh.ZError as exc:  # the session closed under it (the node stops)
            self.ctx.log.info("probe to %s ended: %s", req.cav, exc)
        finally:
            self.services.probe.release(ticket)

    def _end_probes(self, deadline: float) -> list[str]:
        """Refuse every request from now on and end the probes (each at its next slot) by
        ``deadline`` (monotonic); the names of those still running after it."""
        self.services.close()
        self._probe_stop.set()
        with self._probes_lock:
            probes = list(self.probes)
        for thread in probes:
            thread.join(max(0.0, deadline - time.monotonic()))
        return [t.name for t in probes if t.is_alive()]

    def _count_refusals(self, now: float, force: bool = False) -> None:
        """The refusals since the last rows, as ``rsu_refused`` rows (every REFUSED_EVERY_S)."""
        if force or now - self._refused_at >= REFUSED_EVERY_S:
            self._refused_at = now
            for row in self.services.rows(time.time_ns()):
                self.refusals.add(**row)

    def _on_plan(self, sample: zenoh.Sample) -> None:
        import json

        try:
            plan = json.loads(sample.payload.to_bytes())
            names = []
            for need in plan.get("needs", []):
                # this RSU's own twin by what agents' manifests name it (an imported twin: its name, not its path)
                at = self.spec.twin_id if need["intersection"] == self.spec.intersection else need["intersection"]
                name = need.get("agent") or self.store.select(at, str(need["direction"]),
                                                              need.get("time_of_day"), need.get("weather"))
                if name:
                    names.append(name)
            new = [n for n in names if n not in self._prefetched]
            if new:
                self.store.prefetch(new)
                self._prefetched.update(new)
                self.ctx.log.info("cloud plan: prefetched %s for %s", new,
                                  [n.get("cav") for n in plan.get("needs", [])])
        except Exception as exc:  # noqa: BLE001
            self.ctx.log.error("bad cloud plan: %s", exc)

    # ---- main loop
    def run(self) -> int:
        ctx, spec = self.ctx, self.spec
        listen = [spec.cp_listen, spec.agents_listen, spec.direct_listen]
        if spec.quic_listen:
            listen.append(spec.quic_listen)
        self._prefetched: set[str] = set(self.resume.prefetched if self.resume else ())
        # a SIGCONT since the last turn: the process was stopped (a plain flag: a handler that took a
        # lock could deadlock on the main thread holding it)
        self._continued = False
        signal.signal(signal.SIGCONT, self._on_sigcont)
        self.session = bus.peer(listen, connect=[spec.backhaul_connect], lowlatency=self.lowlatency)
        try:
            world = bus.client_via(spec.world_connect)
        except zenoh.ZError as exc:
            if self.resume is None or not ctx.stop.is_set():
                self.session.close()
                raise
            # re-executed while the run was being stopped: the world is gone, and so is the work
            ctx.log.info("stopped while it re-executed itself, before the world could be reached (%s)", exc)
            closers = bus.start_closing([self.session])
            for table in (self.cp_tx, self.served, self.stalls, self.refusals):
                table.close()
            self.left_behind = bus.still_closing(closers, time.monotonic() + STOP_BUDGET_S)
            return 0
        try:
            token = self.session.liveliness().declare_token(bus.K.alive(ctx.id))
            encoding = ctx.plan.cp.encoding
            names, gid = publisher_identity(ctx.id, encoding, str(self.session.zid()))
            self.logic.use_gid(gid)
            ros2_tokens = [self.session.liveliness().declare_token(n) for n in names]
            pub = bus.datagram_publisher(self.session, bus.K.cp_for(ctx.id, encoding))
            mirror = bus.datagram_publisher(self.session, bus.K.cp_direct(ctx.id))
            services = self.declare_services(self.session)
            s_plan = self.session.declare_subscriber(bus.K.plan(ctx.id), self._on_plan)
            s_truth = world.declare_subscriber(bus.K.truth(ctx.id), self._on_truth)
            restarts = self.resume.restarts if self.resume else 0
            ctx.ready(agents=list(self.store.names), restarts=restarts)
            if restarts:
                ctx.log.info("re-executed after a freeze (%d so far): sessions open again, CP from seq %d",
                             restarts, self.logic.seq + 1)
            watch = StallWatch(time.monotonic(), count=self.resume.stalls if self.resume else 0)
            self._continued = False
            while not ctx.stop.is_set():
                self._count_refusals(time.monotonic())
                stall = self._check_stall(watch)
                if stall is not None and stall.restart and not ctx.stop.is_set():
                    self._reexec(stall, restarts + 1)  # returns only if the exec failed
                try:
                    payload = self.frames.get(timeout=0.2)
                except queue.Empty:
                    continue
                self._publish(payload, pub, mirror)
            for e in (s_truth, s_plan, *services, mirror, pub, *ros2_tokens, token):
                e.undeclare()
            return 0
        finally:
            # bounded, as the CAV's: a close to a peer that is frozen or gone blocks ~10 s (bus.start_closing)
            deadline = time.monotonic() + STOP_BUDGET_S
            self.left_behind = self._end_probes(min(deadline, time.monotonic() + 0.5))
            closers = bus.start_closing([world, self.session])
            self._count_refusals(time.monotonic(), force=True)
            self.cp_tx.close()
            self.served.close()
            self.stalls.close()
            self.refusals.close()
            self.left_behind += bus.still_closing(closers, deadline)

    def _check_stall(self, watch: StallWatch) -> Stall | None:
        continued, self._continued = self._continued, False
        stall = watch.tick(time.monotonic(), continued=continued)
        if stall is not None:
            self.stalls.add(t_ns=time.time_ns(), gap_s=stall.gap_s, stalls=stall.count, restarted=stall.restart)
            self.ctx.log.warning("this RSU was stalled for %.1f s (past zenoh's lease): its peers' sessions "
                                 "to it are gone (%d stalls so far)%s", stall.gap_s, stall.count,
                                 "; re-executing it, so that its listeners accept sessions again"
                                 if stall.restart else "")
        return stall

    def _reexec(self, stall: Stall, restarts: int) -> None:
        """Replace this process by a fresh one of the same command line (same pid), after ``stall``.

        Its zenoh sessions are not closed: a close of a wedged peer blocks for zenoh's 10 s and may
        keep the port, while exec closes every socket (close-on-exec) at once. The tables are
        flushed, not closed: the new life appends to their JSON lines."""
        self._count_refusals(time.monotonic(), force=True)
        for table in (self.cp_tx, self.served, self.stalls, self.refusals):
            table.flush()
        state = Resume(seq=self.logic.seq, stalls=stall.count, restarts=restarts, refused=dict(self.logic.refused),
                       prefetched=tuple(sorted(self._prefetched)))
        self.ctx.emit("restart", gap_s=round(stall.gap_s, 3), restarts=restarts, seq=self.logic.seq)
        for handler in logging.getLogger().handlers:  # the log's last lines; the new life appends to it
            handler.flush()
        sys.stderr.flush()
        # its secrets go to the next life as they came: on an inherited socket (pki.handover_env)
        env = dict(os.environ, **{RESUME_ENV: state.to_json()}, **pki.handover_env())
        try:
            os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
        except OSError as exc:  # carry on as before: the stall is recorded, CP may not come back
            self.ctx.log.error("could not re-execute %s: %s", sys.executable, exc)

    def _on_sigcont(self, signum, frame) -> None:  # noqa: ANN001
        self._continued = True

    def _publish(self, payload: bytes, pub, mirror) -> None:
        meta, gt = truth_from_message(payload)
        out = self.logic.encode(self.perception.perceive(gt))
        t_send = time.time_ns()  # the publish stamp: the E2E latency excludes perception and encoding
        send = self.logic.send(out, t_send, world_frame=int(meta["frame"]), run_t=float(meta["run_t"]),
                               world_wall_ns=int(meta["wall_ns"]))
        extra = {} if send.attachment is None else {"attachment": send.attachment}  # compact: a plain put
        if send.publish:
            pub.put(send.data, **extra)
        if send.mirror:
            mirror.put(send.data, **extra)
        if send.log:
            self.ctx.log.error("%s", send.log)
        self.cp_tx.add(**send.tx_row)

    @property
    def oversize(self) -> int:
        """CP frames refused as over the low-latency transport's limit so far."""
        return self.logic.oversize


def main(ctx: NodeContext) -> int:
    """Run the RSU until told to stop; then end the process at once (``runtime.end_process``)."""
    node = RsuNode(ctx)
    end_process(ctx, node.run(), node.left_behind)
