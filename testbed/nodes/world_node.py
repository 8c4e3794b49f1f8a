"""The world process: one SUMO twin stepped at 10 Hz in real time, ground truth on the world bus.

The world bus is the physical world, not a radio: it is a direct zenoh path
(this process is a peer listening on its ``world_listen`` endpoint; RSU, CAV
and link processes connect to it as clients) and it is never impaired.

Every 100 ms: ``SumoWorld.step()``, then ``ldt/world/<rsu>/truth`` (every
object, RSU frame, ``pack_arrays``) and ``ldt/world/<rsu>/cavs`` (the pose of
every CAV of this twin). A scripted CAV follows its route's lane centreline at
its speed from its departure time; it is not a SUMO vehicle, so human drivers
do not react to it.

A CAV with ``drive: closed`` is SUMO's ego instead (one per twin): its CAV
process sends ``(v_r, delta)`` on ``ldt/world/<rsu>/control/<cav>`` after each
frame, and the world moves it through the kinematic bicycle model
(``testbed.rl.kinematics``, 10 Hz) with ``SumoWorld.move_ego``, so the human
drivers react to it. Step *k* applies the control computed from frame *k-1*;
when it has not arrived by then, the step is a **control deadline miss**: the
previous command is held (a vehicle's actuators keep the last setpoint) and
the miss is counted (``world_ticks.control_on_time``). The world measures the
ego's pass through the local range on ground truth (``ClosedLoopCav``,
``tables/passes``).

Real time: step *k* is due at ``t0 + k * 0.1 s``; a step that ends after its
deadline is a deadline miss (``tables/world_ticks``).

Traffic (the RSU's ``traffic``): ``reactive`` is SUMO's; ``replay`` replays the plan's object
log instead (``testbed.twin.replay.ReplayWorld``, its sha256 checked against the plan's): the
same truth messages, the ego still moved by the CAV's control through the bicycle model, the
recorded objects non-reactive and the ground truth of the pass's KPIs. Run *k* starts at the
log frame the fast mode starts it at (``find_start``'s ``rule_pose``: the rule is judged at the
fast mode's start spot; the objects on the networked ego's own spot are left out). The run
ends early, logged, when the log does.
"""

from __future__ import annotations

import time

from testbed.nodes import bus
from testbed.nodes.runtime import NodeContext, pack_arrays, unpack_arrays
from testbed.runs.plan import CavPlan, DrivePlan
from testbed.runs.tables import Table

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


def cav_route(intersection: int | str, direction: str, approach: str | None):
    """A CAV's route at its twin (a number or a twin's profile path): the paper's default right turn at a
    shipped twin when no approach is named, else ``direction`` from ``approach`` (``LaneMap.route``)."""
    from testbed.rl.lanes import DEFAULT_ROUTES, LaneMap

    lanes = LaneMap.for_intersection(intersection)
    if approach is None and direction == "right" and lanes.number in DEFAULT_ROUTES:
        return lanes.default_route()
    return lanes.route(direction, approach)


def open_world(plan, rsu_id: str):
    """The world of ``rsu_id``'s twin as the plan says: its replayed log (checked against its sha256) or
    its SUMO twin (for a twin folder of one's own: its profile, checked against the plan's sha256, whose
    network and demand SUMO drives). What ``main`` steps; a test opens it without a run."""
    from testbed.errors import UserError

    rsu = plan.rsus[rsu_id]
    if rsu.twin is not None:
        import hashlib
        from pathlib import Path

        path = Path(rsu.twin.profile)
        sha = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "missing"
        if sha != rsu.twin.profile_sha256:
            raise UserError(f"{path}: the twin's profile changed since the run was planned (sha256 {sha[:12]}, "
                            f"planned {rsu.twin.profile_sha256[:12]}): plan the run again")
    if rsu.traffic == "replay":
        from testbed.twin.replay import ReplayWorld

        world = ReplayWorld(rsu.intersection, rsu.traffic_log)
        if world.sha256 != rsu.traffic_log_sha256:
            world.close()
            raise UserError(f"{rsu.traffic_log}: changed since the run was planned (sha256 {world.sha256[:12]}, "
                            f"planned {str(rsu.traffic_log_sha256)[:12]})")
        return world
    from testbed.twin.world import SumoWorld

    return SumoWorld(rsu.intersection, rsu.density, seed=rsu.seed, live_port=live_port_of(plan, rsu_id))


class ScriptedCav:
    """A CAV that follows its route's centreline at constant speed from its departure time."""

    def __init__(self, spec: CavPlan, centre_rsu: tuple[float, float]) -> None:
        self.id = spec.id
        self.route = cav_route(spec.intersection, spec.direction, spec.approach)
        s_centre, _ = self.route.project(centre_rsu[0], centre_rsu[1])
        self.s0 = float(s_centre) - spec.start_before_m
        self.v = spec.speed_kmh / 3.6
        self.depart = spec.depart_s

    def pose(self, t: float) -> tuple[float, float, float, float, bool]:
        """(x, y, yaw, speed, driving) at real-time second ``t`` of the run."""
        dt = max(0.0, t - self.depart)
        x, y, yaw = self.route.point_at(self.s0 + self.v * dt)
        return x, y, yaw, (self.v if t >= self.depart else 0.0), t >= self.depart


class ClosedLoopCav:
    """The ego: a kinematic bicycle driven by the CAV process's control, placed in SUMO every step.

    The world is the referee of the drive: after each step it measures the ego against the
    ground truth (``testbed.rl.env.PassMeter``, the fast mode's definitions: the objects within
    the RSU's sensor range, not what the CAV perceived). The **pass** begins at the first frame
    the ego's centre is inside the local driving range (15 m of the junction centre by default:
    ``testbed.rl.env.range_centre`` of the drive's ``range_reference``) and ends when it leaves
    (completed or not), after ``max_pass_s`` (timed out), or when the run ends; its row goes to
    ``tables/passes``. Collisions are also counted over the whole drive (the approach too).
    """

    def __init__(self, spec: CavPlan, world, centre_rsu: tuple[float, float], drive: DrivePlan, seed: int,
                 density: str, table: Table) -> None:
        import threading

        from testbed.rl import env
        from testbed.rl.kinematics import BicycleState, KinematicBicycle
        from testbed.rl.reward import load_reward_config

        self._env = env  # the pass meter's pieces, imported once, not in the 10 Hz step

        self.id = spec.id
        self.rsu = spec.rsu
        scripted = ScriptedCav(spec, centre_rsu)
        self.route = scripted.route
        self.depart = scripted.depart
        self.config = env.EnvConfig(max_episode_s=drive.max_pass_s, range_reference=drive.range_reference)
        self.max_approach_s = drive.max_approach_s
        cfg = self.config
        # the one rule the CAV's mode switch follows too (its CavConfig.range_centre, cav_node)
        self.range_centre = env.range_centre(world.intersection, cfg.range_reference)
        s_enter, self.s_exit_m = env.range_crossings(self.route, self.range_centre, cfg.local_range_m)
        s0 = scripted.s0 if spec.start_before_range_m is None else s_enter - spec.start_before_range_m
        x, y, yaw = self.route.point_at(s0)
        self.start = {"episode": spec.episode}
        if spec.episode is not None:
            # a replay judges the start rule at the fast mode's spot (the same log frame as the fast mode)
            fast_pose = self.route.point_at(env.start_s(self.route, self.range_centre, cfg,
                                                        env.route_stop_line_m(self.route)))
            info = env.find_start(world, seed, spec.episode, density, (x, y, yaw), cfg, rule_pose=fast_pose)
            # the passes table's start columns (a replay's log frame etc. are in the world's log)
            self.start |= {key: info[key] for key in ("start_time_s", "objects_in_area", "density_class", "matched")}
            self.replay_start = {key: v for key, v in info.items() if key not in self.start}
        else:
            self.start |= {"start_time_s": round(world.time_s, 9), "objects_in_area": None, "density_class": None,
                           "matched": None}
        self.bicycle = KinematicBicycle(l_base_m=cfg.l_base_m)
        self.state = BicycleState(x, y, yaw, 0.0)
        self.world = world
        lane = self.route.lanes[0]
        world.add_ego(self.route.edges, depart_pos_m=max(0.0, s0 + 0.5 * cfg.ego_length_m),
                      length_m=cfg.ego_length_m, width_m=cfg.ego_width_m, ego_id=self.id,
                      depart_lane=int(lane.rsplit("_", 1)[1]) if lane.rsplit("_", 1)[-1].isdigit() else "best")
        world.move_ego(x, y, yaw)
        if spec.stopped_car_m is not None:
            world.add_stopped_vehicle(f"{self.id}.stopped-car", self.route.edges,
                                      *self.route.point_at(s0 + spec.stopped_car_m))
        self.lane_width_m = float(world.intersection.lane_width_m)
        self.sensor_range_m = float(world.intersection.sensor_range_m)
        self.reward_cfg = load_reward_config("default")
        self.table = table
        self.command = (0.0, 0.0)
        self.mode = "conventional"
        self.on_time = True
        self._latest: dict | None = None
        self._lock = threading.Lock()
        self.misses = 0
        self.phase = "waiting"  # waiting -> approach -> pass -> over
        self.meter = None
        self.enter: tuple[int, float, int] | None = None
        self.drive_hits: set[str] = set()
        self.pass_local_steps = 0
        self.pass_misses = 0
        self.over_at_k: int | None = None
        self.result: dict | None = None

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
        self.on_time = bool(on_time or not driving or k == 0)
        if driving:
            self.state = self.bicycle.step(self.state, *self.command, FRAME_S)
            if self.phase == "waiting":
                self.phase = "approach"
        self.world.move_ego(self.state.x, self.state.y, self.state.yaw)
        return {"control_on_time": self.on_time, "control_frame": None if msg is None else int(msg.get("frame", -1)),
                "v_r": self.command[0], "delta": self.command[1], "drive_mode": self.mode}

    def after_step(self, gt, k: int, t_run: float, wall_ns: int) -> dict:
        """Measure the step the world just made (ground truth); the world_ticks columns of the drive."""
        env = self._env
        st, cfg = self.state, self.config
        sumo_hits = self.world.ego_collisions()
        cols = {"phase": self.phase, "ego_collisions": ",".join(sumo_hits), "r_total": None, "r_safety": None,
                "ttc_s": None}
        if self.phase != "pass":  # inside the pass the meter finds the overlaps (once per step)
            hit = env.boxes_overlap((st.x, st.y, st.yaw, cfg.ego_length_m, cfg.ego_width_m), gt.x, gt.y, gt.yaw,
                                    gt.length, gt.width)
            self.drive_hits.update(gt.sumo_id[i] for i in hit.nonzero()[0])
        if self.phase == "approach":
            inside = (st.x - self.range_centre[0]) ** 2 + (st.y - self.range_centre[1]) ** 2 \
                <= cfg.local_range_m ** 2
            if inside:
                self.phase = "pass"
                self.enter = (k, t_run, wall_ns)
                self.meter = env.PassMeter(self.route, self.range_centre, self.s_exit_m, self.lane_width_m,
                                       self.reward_cfg, cfg, inside_at_start=True)
            elif t_run - self.depart >= self.max_approach_s:
                self.finish("never reached the local range", k, t_run, wall_ns)
        elif self.phase == "pass":
            _, terms, done, info = self.meter.step(st, gt, env.truth_objects(gt, self.sensor_range_m), sumo_hits)
            self.drive_hits.update(info["new_collisions"])
            self.pass_local_steps += self.mode == "local"
            self.pass_misses += not self.on_time
            cols |= {"r_total": terms.total, "r_safety": terms.safety, "ttc_s": info["ttc_s"]}
            if done:
                why = ("timed out" if self.meter.timed_out else "left the range" if not self.meter.hit
                       or not cfg.stop_on_collision else "collision")
                self.finish(why, k, t_run, wall_ns)
        return cols

    def finish(self, ended_by: str, k: int, t_run: float, wall_ns: int) -> None:
        """Write the pass's row (once)."""
        if self.result is not None:
            return
        self.phase = "over"
        self.over_at_k = k
        m = self.meter
        kpis = m.kpis() if m is not None else {}
        kpis["collided_with"] = ",".join(kpis.get("collided_with", ()))
        self.result = {
            "cav": self.id, "rsu": self.rsu, "started": m is not None, "ended_by": ended_by,
            "enter_frame": None if self.enter is None else self.enter[0],
            "enter_run_t": None if self.enter is None else self.enter[1],
            "enter_wall_ns": None if self.enter is None else self.enter[2],
            "exit_frame": k, "exit_run_t": t_run, "exit_wall_ns": wall_ns, **kpis,
            "local_steps": self.pass_local_steps, "control_misses": self.pass_misses,
            "drive_collisions": len(self.drive_hits), "drive_collided_with": ",".join(sorted(self.drive_hits)),
            **{f"start_{key}": v for key, v in self.start.items()},
        }
        self.table.add(**self.result)
        self.table.flush()

    def pose(self) -> list:
        st = self.state
        return [st.x, st.y, st.yaw, st.v, True]


def live_port_of(plan, rsu_id: str) -> int | None:
    """The port of ``rsu_id``'s world for a user's TraCI client (``Plan.live_world_port`` + the RSU's
    index in ``plan.rsus``), or None."""
    if plan.live_world_port is None:
        return None
    return plan.live_world_port + list(plan.rsus).index(rsu_id)


def main(ctx: NodeContext) -> int:
    plan = ctx.plan
    rsu_id = ctx.id.removeprefix("world-")
    rsu = plan.rsus[rsu_id]
    duration = plan.duration_s
    where = (f"twin {rsu.twin.name} ({rsu.twin.folder})" if rsu.twin is not None
             else f"intersection {rsu.intersection}")
    world = open_world(plan, rsu_id)
    if rsu.traffic == "replay":
        ctx.log.info("replayed traffic at %s: %s (sha256 %s, %d frames), density %s, seed %d",
                     where, rsu.traffic_log, world.sha256[:12], world.n_frames, rsu.density, rsu.seed)
        if plan.live_world_port is not None:
            ctx.log.warning("live world: a replayed log has no SUMO to attach a TraCI client to")
    else:
        ctx.log.info("SUMO twin of %s, density %s, seed %d, network %s, demand %s", where, rsu.density, rsu.seed,
                     world.net_path, world.demand.path)
        if world.live_port is not None:
            ctx.log.info("live world: a TraCI client of your own may attach at %s:%d", *world.live_address)
    ticks = Table(ctx.run_dir, "world_ticks", ctx.id)
    session = None
    ego = None
    k = 0
    try:
        world.advance(plan.warmup_s)
        mine = [c for c in plan.cavs.values() if c.rsu == rsu_id]
        cavs = [ScriptedCav(c, world.intersection.centre_rsu) for c in mine if c.drive != "closed"]
        session = bus.peer([rsu.world_listen])
        ego = None
        for c in mine:
            if c.drive == "closed":
                passes = Table(ctx.run_dir, "passes", ctx.id)
                ego = ClosedLoopCav(c, world, world.intersection.centre_rsu, plan.drive, rsu.seed,
                                    rsu.density, passes)
                if ego.start["episode"] is not None:
                    ctx.log.info("episode %d: start at frame time %.1f s, %s objects in the area (%s, matched: %s)",
                                 ego.start["episode"], ego.start["start_time_s"], ego.start["objects_in_area"],
                                 ego.start["density_class"], ego.start["matched"])
                    if getattr(ego, "replay_start", None):
                        ctx.log.info("replay start: %s", ego.replay_start)
                session.declare_subscriber(f"ldt/world/{rsu_id}/control/{c.id}", ego.on_control)
        pub_truth = session.declare_publisher(bus.K.truth(rsu_id))
        pub_cavs = session.declare_publisher(bus.K.cavs(rsu_id))
        from testbed.nodes.ros2_pub import Ros2Topics, truth_cdr
        from testbed.nodes.rsu_logic import rsu_map_origin

        ros2 = Ros2Topics(session, rsu_id, ("truth",), node="ldt_world_" + rsu_id.replace("-", "_"))
        origin = rsu_map_origin(rsu.intersection)
        ctx.ready(cavs=len(cavs))
        ctx.go.wait()
        if ctx.stop.is_set():
            return 0
        t0 = time.monotonic()
        epoch_ns = time.time_ns()
        ctx.emit("started", epoch_ns=epoch_ns)
        k, misses = 0, 0
        n_frames = int(round(duration / FRAME_S))
        while k < n_frames and not ctx.stop.is_set():
            if rsu.traffic == "replay" and world.frame_index >= world.n_frames:
                ctx.log.warning("the replayed log ended after %d frames of the run", k)
                break
            due = t0 + k * FRAME_S
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            start = time.monotonic()
            t_run = k * FRAME_S
            control = ego.before_step(k, t_run) if ego is not None else {}
            gt = world.step()
            poses = {c.id: c.pose(t_run) for c in cavs}
            wall_ns = time.time_ns()
            if ego is not None:
                poses[ego.id] = ego.pose()
                control |= ego.after_step(gt, k, t_run, wall_ns)
                if ego.over_at_k == k:
                    ctx.emit("pass", **{key: ego.result[key] for key in ("cav", "ended_by", "travel_time_s",
                                                                         "collisions", "local_steps")
                                        if key in ego.result})
                    end_after = plan.drive.end_after_pass_s
                    if end_after is not None:
                        n_frames = min(n_frames, k + 1 + int(round(end_after / FRAME_S)))
            pub_truth.put(truth_message(gt, t_run, wall_ns))
            ros2.put("truth", lambda gt=gt, t=t_run: truth_cdr(gt, t, origin))  # built only while someone listens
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
        if ego is not None:
            ego.finish("run ended", k, k * FRAME_S, time.time_ns())
            ego.table.close()
        ticks.close()
        if session is not None:
            session.close()
        world.close()
