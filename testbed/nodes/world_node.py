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

Real time: step *k* is due at ``t0 + k * 0.1 s``; a step that ends after its
deadline is a deadline miss (``tables/world_ticks``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from testbed.nodes import bus
from testbed.nodes.runtime import NodeContext, pack_arrays
from testbed.nodes.tables import Table

FRAME_S = 0.1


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
        cavs = [ScriptedCav(c, world.intersection.centre_rsu) for c in plan["cavs"].values() if c["rsu"] == rsu_id]
        session = bus.peer([rsu["world_listen"]])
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
            gt = world.step()
            t_run = k * FRAME_S
            poses = {c.id: c.pose(t_run) for c in cavs}
            wall_ns = time.time_ns()
            meta = {"t": gt.t, "frame": gt.frame, "run_t": t_run, "wall_ns": wall_ns, "sumo_id": gt.sumo_id}
            arrays = {f: getattr(gt, f) for f in ("category", "length", "width", "x", "y", "yaw", "v", "v_lon",
                                                  "v_lat", "true_direction", "parked")}
            pub_truth.put(pack_arrays(meta, arrays))
            pub_cavs.put(pack_arrays({"run_t": t_run, "wall_ns": wall_ns, "frame": gt.frame,
                                      "cavs": {cid: list(p) for cid, p in poses.items()}}, {}))
            end = time.monotonic()
            late = end - (due + FRAME_S)
            if late > 0:
                misses += 1
            ticks.add(frame=k, run_t=t_run, wall_ns=wall_ns, step_ms=(end - start) * 1e3,
                      start_late_ms=max(0.0, (start - due) * 1e3), deadline_miss=late > 0, objects=len(gt))
            if k % 10 == 0:
                ctx.emit("tick", run_t=t_run, objects=len(gt), misses=misses)
            k += 1
        ctx.log.info("%d frames, %d deadline misses", k, misses)
        ctx.emit("done", frames=k, misses=misses)
        # stay up (publishing nothing) until told to stop, so that nodes still draining see the bus
        ctx.stop.wait()
        return 0
    finally:
        ticks.close()
        if session is not None:
            session.close()
        world.close()
