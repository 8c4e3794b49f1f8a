"""The world process: one SUMO twin stepped at 10 Hz in real time, ground truth on the world bus.

The world bus is the physical world, not a radio: it is a direct zenoh path
(this process is a peer listening on its ``world_listen`` endpoint; RSU, CAV
and link processes connect to it as clients) and it is never impaired.

Every 100 ms: ``SumoWorld.step()``, then ``ldt/world/<rsu>/truth`` (every
object, RSU frame, ``pack_arrays``) and ``ldt/world/<rsu>/cavs`` (the pose of
every CAV of this twin). In this stage the CAVs are scripted: each follows its
route's lane centreline at its speed from its departure time (the closed
driving loop, where a CAV's own control moves it in SUMO, is the next
stage); they are not SUMO vehicles, so human drivers do not react to them.

A CAV with ``drive: closed`` is SUMO's ego instead (one per twin): its CAV
process sends ``(v_r, delta)`` on ``ldt/world/<rsu>/control/<cav>`` after each
frame, and the world moves it through the kinematic bicycle model
(``testbed.rl.kinematics``, 10 Hz) with ``SumoWorld.move_ego``, so the human
drivers react to it. Step *k* applies the control computed from frame *k-1*;
when it has not arrived by then, the step is a **control deadline miss**: the
previous command is held (a vehicle's actuators keep the last setpoint) and
the miss is counted (``world_ticks.control_on_time``).

Real time: step *k* is due at ``t0 + k * 0.1 s``; a step that ends after its
deadline is a deadline miss (``tables/world_ticks``).
"""

from __future__ import annotations

import time

from testbed.nodes import bus
from testbed.nodes.runtime import NodeContext, pack_arrays, unpack_arrays
from testbed.nodes.tables import Table

FRAME_S = 0.1
#: the ground-truth arrays a truth message carries (GroundTruthFrame's fields)
TRUTH_FIELDS = ("category", "length", "width", "x", "y", "yaw", "v", "v_lon", "v_lat", "true_direction", "parked")


def truth_message(gt, run_t: float, wall_ns: int) -> bytes:
    """``ldt/world/<rsu>/truth``: one GroundTruthFrame and the run clock (``truth_from_message`` reads it)."""
    meta = {"t": gt.t, "frame": gt.frame, "run_t": run_t, "wall_ns": wall_ns, "sumo_id": gt.sumo_id}
    return pack_arrays(meta, {f: getattr(gt, f) for f in TRUTH_FIELDS})


def truth_from_message(payload: bytes):
    """(meta, GroundTruthFrame) of a truth message."""
    from testbed.twin.frame import GroundTruthFrame

    meta, a = unpack_arrays(payload)
    return meta, GroundTruthFrame(t=meta["t"], frame=meta["frame"], sumo_id=meta["sumo_id"],
                                  **{f: a[f] for f in TRUTH_FIELDS})


def cav_route(intersection: int, direction: str, approach: str | None):
    from testbed.rl.lanes import LaneMap

    lanes = LaneMap.for_intersection(intersection)
    return lanes.default_route() if approach is None and direction == "right" else lanes.route(direction, approach)


class ScriptedCav:
    """A CAV that follows its route's centreline at constant speed from its departure time."""

    def __init__(self, spec: dict, centre_rsu: tuple[float, float]) -> None:
        self.id = spec["id"]
        self.route = cav_route(spec["intersection"], spec["direction"], spec.get("approach"))
        s_centre, _ = self.route.project(centre_rsu[0], centre_rsu[1])
        self.s0 = float(s_centre) - float(spec["start_before_m"])
        self.v = float(spec["speed_kmh"]) / 3.6
        self.depart = float(spec["depart_s"])

    def pose(self, t: float) -> tuple[float, float, float, float, bool]:
        """(x, y, yaw, speed, driving) at real-time second ``t`` of the run."""
        dt = max(0.0, t - self.depart)
        x, y, yaw = self.route.point_at(self.s0 + self.v * dt)
        return x, y, yaw, (self.v if t >= self.depart else 0.0), t >= self.depart


class ClosedLoopCav:
    """The ego: a kinematic bicycle driven by the CAV process's control, placed in SUMO every step."""

    def __init__(self, spec: dict, world, centre_rsu: tuple[float, float]) -> None:
        import threading

        from testbed.rl.kinematics import BicycleState, KinematicBicycle

        self.id = spec["id"]
        scripted = ScriptedCav(spec, centre_rsu)
        self.route = scripted.route
        self.depart = scripted.depart
        x, y, yaw = self.route.point_at(scripted.s0)
        self.bicycle = KinematicBicycle()
        self.state = BicycleState(x, y, yaw, 0.0)
        self.world = world
        lane = self.route.lanes[0]
        world.add_ego(self.route.edges, depart_pos_m=max(0.0, scripted.s0 + 2.25), ego_id=self.id,
                      depart_lane=int(lane.rsplit("_", 1)[1]) if lane.rsplit("_", 1)[-1].isdigit() else "best")
        world.move_ego(x, y, yaw)
        self.command = (0.0, 0.0)
        self.mode = "conventional"
        self._latest: dict | None = None
        self._lock = threading.Lock()
        self.misses = 0

    def on_control(self, sample) -> None:
        import json

        try:
            msg = json.loads(sample.payload.to_bytes())
            with self._lock:
                self._latest = msg
        except ValueError:
            pass

    def before_step(self, k: int, t_run: float) -> dict:
        """Apply the control computed from frame k-1 (or hold the last one: a deadline miss)."""
        with self._lock:
            msg = self._latest
        on_time = msg is not None and int(msg.get("frame", -1)) == k - 1
        driving = t_run >= self.depart
        if on_time:
            self.command = (float(msg["v_r"]), float(msg["delta"]))
            self.mode = str(msg.get("mode", "?"))
        elif driving and k > 0:
            self.misses += 1
        if driving:
            self.state = self.bicycle.step(self.state, *self.command, FRAME_S)
        self.world.move_ego(self.state.x, self.state.y, self.state.yaw)
        return {"control_on_time": bool(on_time or not driving or k == 0), "control_frame":
                None if msg is None else int(msg.get("frame", -1)), "v_r": self.command[0],
                "delta": self.command[1], "drive_mode": self.mode}

    def pose(self) -> list:
        st = self.state
        return [st.x, st.y, st.yaw, st.v, True]


def main(ctx: NodeContext) -> int:
    from testbed.twin.world import SumoWorld

    plan = ctx.plan
    rsu_id = ctx.id.removeprefix("world-")
    rsu = plan["rsus"][rsu_id]
    duration = float(plan["duration_s"])
    ctx.log.info("SUMO twin of intersection %d, density %s, seed %d", rsu["intersection"], rsu["density"],
                 rsu["seed"])
    world = SumoWorld(rsu["intersection"], rsu["density"], seed=rsu["seed"])
    ticks = Table(ctx.run_dir, "world_ticks", ctx.id)
    session = None
    try:
        world.advance(float(plan["warmup_s"]))
        mine = [c for c in plan["cavs"].values() if c["rsu"] == rsu_id]
        cavs = [ScriptedCav(c, world.intersection.centre_rsu) for c in mine if c.get("drive") != "closed"]
        session = bus.peer([rsu["world_listen"]])
        ego = None
        for c in mine:
            if c.get("drive") == "closed":
                ego = ClosedLoopCav(c, world, world.intersection.centre_rsu)
                session.declare_subscriber(f"ldt/world/{rsu_id}/control/{c['id']}", ego.on_control)
        pub_truth = session.declare_publisher(bus.K.truth(rsu_id))
        pub_cavs = session.declare_publisher(bus.K.cavs(rsu_id))
        ctx.emit("ready", cavs=len(cavs))
        ctx.go.wait()
        if ctx.stop.is_set():
            return 0
        t0 = time.monotonic()
        epoch_ns = time.time_ns()
        ctx.emit("started", epoch_ns=epoch_ns)
        k, misses = 0, 0
        n_frames = int(round(duration / FRAME_S))
        while k < n_frames and not ctx.stop.is_set():
            due = t0 + k * FRAME_S
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            start = time.monotonic()
            t_run = k * FRAME_S
            control = ego.before_step(k, t_run) if ego is not None else {}
            gt = world.step()
            poses = {c.id: c.pose(t_run) for c in cavs}
            if ego is not None:
                poses[ego.id] = ego.pose()
                hits = world.ego_collisions()
                control["ego_collisions"] = ",".join(hits)  # SUMO's collision partners in this step
            wall_ns = time.time_ns()
            pub_truth.put(truth_message(gt, t_run, wall_ns))
            pub_cavs.put(pack_arrays({"run_t": t_run, "wall_ns": wall_ns, "frame": gt.frame, "k": k,
                                      "cavs": {cid: list(p) for cid, p in poses.items()}}, {}))
            end = time.monotonic()
            late = end - (due + FRAME_S)
            if late > 0:
                misses += 1
            ticks.add(frame=k, run_t=t_run, wall_ns=wall_ns, step_ms=(end - start) * 1e3,
                      start_late_ms=max(0.0, (start - due) * 1e3), deadline_miss=late > 0, objects=len(gt),
                      **control)
            if k % 10 == 0:
                ctx.emit("tick", run_t=t_run, objects=len(gt), misses=misses)
            k += 1
        ctx.log.info("%d frames, %d deadline misses, %d control deadline misses", k, misses,
                     ego.misses if ego is not None else 0)
        ctx.emit("done", frames=k, misses=misses)
        # stay up (publishing nothing) until told to stop, so that nodes still draining see the bus
        ctx.stop.wait()
        return 0
    finally:
        ticks.close()
        if session is not None:
            session.close()
        world.close()
