"""A node's ROS 2 topics on rmw_zenoh's mapping: the ego's and the world's (``testbed.messages.ego``).

One :class:`Ros2Topics` per entity (a CAV, a world): it declares rmw_zenoh's liveliness tokens
(the node ``ldt_<id>`` and one publisher per topic), one zenoh publisher per topic on rmw_zenoh's
key expression, and puts each message with rmw_zenoh's attachment (sequence number, source
timestamp, the publisher's GID), so a ROS 2 node on rmw_zenoh sees the topics in ``ros2 topic
list`` and can echo them.

Encoding costs (rosbags builds Python objects per field: ~0.1 ms an odometry, a few ms a truth
frame of 50 objects) are paid only while someone listens: :meth:`Ros2Topics.put` takes a function
that makes the bytes and calls it only when zenoh reports a matching subscriber (``matching_status``;
the tap, a ROS 2 node), so a run that nobody watches does the same work as before.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from testbed.messages import ego, rmw_zenoh


class Ros2Topics:
    """The ROS 2 publishers of ``entity`` (topic kinds ``kinds``, ``ego.TOPICS`` keys) on ``session``."""

    def __init__(self, session: zenoh.Session, entity: str, kinds: Sequence[str], domain_id: int = 0,
                 node: str | None = None) -> None:
        """``node``: the ROS 2 node's name (default ``ldt_<entity>``; a world's is ``ldt_world_<rsu>``,
        so that it does not take its RSU's node name)."""
        self.entity = entity
        names, self.gids = ego.tokens(entity, kinds, str(session.zid()), domain_id, node=node)
        self._tokens = [session.liveliness().declare_token(n) for n in names]
        self._pubs = {k: session.declare_publisher(ego.keyexpr(k, entity, domain_id)) for k in kinds}
        self._seq = dict.fromkeys(kinds, 0)
        self.sent = dict.fromkeys(kinds, 0)
        """Messages put per kind (encoded because someone listened)."""

    def put(self, kind: str, make: Callable[[], bytes]) -> bool:
        """``make()``'s bytes on topic ``kind`` if a subscriber matches; whether it was put."""
        pub = self._pubs[kind]
        try:
            if not pub.matching_status.matching:
                return False
        except zenoh.ZError:
            return False
        self._seq[kind] += 1
        att = rmw_zenoh.encode_attachment(self._seq[kind], time.time_ns(), self.gids[kind])
        pub.put(make(), attachment=att)
        self.sent[kind] += 1
        return True

    def handles(self) -> list[Any]:
        """What the node undeclares at its stop."""
        return [*self._pubs.values(), *self._tokens]

    def undeclare(self) -> None:
        for h in self.handles():
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - its session may be closing
                pass


def truth_cdr(gt: Any, run_t: float, origin_xy: tuple[float, float]) -> bytes:
    """A world's ground-truth frame (RSU frame) as ``/ldt/<rsu>/truth``'s ``TrackedObjects`` in the map frame."""
    import numpy as np

    from testbed.nodes.cp_message import CATEGORY_TO_LABEL
    from testbed.twin.frame import CATEGORIES
    from testbed.twin.perception import CATEGORY_HEIGHT_M

    cat = np.asarray(gt.category, dtype=np.intp)
    heights = np.array([CATEGORY_HEIGHT_M[c] for c in CATEGORIES])
    return ego.encode_objects(run_t, [str(s) for s in gt.sumo_id], CATEGORY_TO_LABEL[cat].tolist(),
                              (np.asarray(gt.x, dtype=float) + origin_xy[0]).tolist(),
                              (np.asarray(gt.y, dtype=float) + origin_xy[1]).tolist(),
                              np.asarray(gt.yaw, dtype=float).tolist(), np.asarray(gt.length, dtype=float).tolist(),
                              np.asarray(gt.width, dtype=float).tolist(), heights[cat].tolist(),
                              np.asarray(gt.v_lon, dtype=float).tolist(), np.asarray(gt.v_lat, dtype=float).tolist())
