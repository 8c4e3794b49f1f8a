"""The cloud process: the control plane. It knows every CAV's route and tells RSUs what to prefetch.

A zenoh router; RSUs reach it through their backhaul relays, CAVs through
their cellular relays (the CAVs' fallback path to an RSU's agents runs over
it too: CAV -cellular-> cloud -backhaul-> RSU). Once a second it publishes
``ldt/cloud/plan/<rsu>``: the CAVs whose route passes that RSU, and the agent
each will need (intersection, direction, time of day, weather) with the
expected arrival, so the RSU can prepare the bundle before the CAV arrives
(``agent``: the bundle by name when the scenario forces one on the CAV).
If the cloud dies, RSUs and CAVs keep working with what they have.
"""

from __future__ import annotations

import json
import time

from testbed.nodes import bus
from testbed.nodes.runtime import NodeContext
from testbed.runs.plan import Plan


def plans(plan: Plan) -> dict[str, dict]:
    """Per RSU, the message the cloud publishes: the CAVs that will pass it and what they need."""
    out: dict[str, dict] = {rid: {"rsu": rid, "needs": []} for rid in plan.rsus}
    for cav in plan.cavs.values():
        if cav.agent == "none":
            continue  # this CAV drives on its planner: nothing to prepare
        rsu = plan.rsus[cav.rsu]
        eta = cav.depart_s + max(0.0, cav.start_before_m - 30.0) / (cav.speed_kmh / 3.6)
        out[cav.rsu]["needs"].append({
            "cav": cav.id, "intersection": rsu.intersection, "direction": cav.direction,
            "time_of_day": cav.time_of_day, "weather": cav.weather, "eta_s": round(eta, 2),
            "agent": None if cav.agent == "auto" else cav.agent})
    return out


def main(ctx: NodeContext) -> int:
    session = bus.router([ctx.plan.cloud_listen])
    try:
        pubs = {rid: session.declare_publisher(bus.K.plan(rid)) for rid in ctx.plan.rsus}
        content = plans(ctx.plan)
        ctx.ready()
        n = 0
        while not ctx.stop.is_set():
            for rid, pub in pubs.items():
                pub.put(json.dumps({**content[rid], "sent_ns": time.time_ns(), "n": n}).encode())
            n += 1
            ctx.stop.wait(1.0)
        return 0
    finally:
        session.close()
