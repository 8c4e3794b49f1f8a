"""The RSU never hands zenoh's low-latency transport a CP message it would drop without a word."""

from __future__ import annotations

import logging

from testbed.nodes import bus
from testbed.nodes.rsu_node import RsuNode


class _Pub:
    def __init__(self) -> None:
        self.sizes: list[int] = []

    def put(self, data: bytes) -> None:
        self.sizes.append(len(data))


class _Ctx:
    def __init__(self) -> None:
        self.log = logging.getLogger("test-rsu-send")


def _rsu(lowlatency: bool, mirror: bool = True) -> RsuNode:
    node = RsuNode.__new__(RsuNode)  # only what _send uses
    node.lowlatency, node.mirror, node.oversize, node.ctx = lowlatency, mirror, 0, _Ctx()
    return node


def test_an_oversize_frame_is_logged_counted_and_not_sent(caplog):
    node, pub, mirror = _rsu(lowlatency=True), _Pub(), _Pub()
    fits, over = bytes(bus.LOWLATENCY_MAX_BYTES), bytes(bus.LOWLATENCY_MAX_BYTES + 1)
    with caplog.at_level(logging.ERROR, logger="test-rsu-send"):
        assert node._send(fits, pub, mirror, frame=1, objects=700)
        assert not node._send(over, pub, mirror, frame=2, objects=710)
        assert not node._send(over, pub, mirror, frame=3, objects=710)
    assert pub.sizes == mirror.sizes == [len(fits)]
    assert node.oversize == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1  # the first, then every 100th
    assert "CP frame 2" in errors[0] and "cp.lowlatency: false" in errors[0] and "710 objects" in errors[0]


def test_without_lowlatency_any_size_is_sent_and_the_mirror_follows_its_setting():
    node, pub, mirror = _rsu(lowlatency=False, mirror=False), _Pub(), _Pub()
    assert node._send(bytes(1_000_000), pub, mirror, frame=1, objects=0)
    assert pub.sizes == [1_000_000] and mirror.sizes == [] and node.oversize == 0
