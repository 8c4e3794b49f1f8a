"""One impairment, one small class; queueing and gating live once, in ``testbed.net.link``.

Each class takes frozen parameters (a spec from ``testbed.net.profile``) and a
random stream of its own; none of them knows about sockets or clocks.
"""

from testbed.net.impairments.delay import JitterDelay
from testbed.net.impairments.gate import ProbabilityGate, flip_bit
from testbed.net.impairments.loss import LOSS_MODELS, make_loss
from testbed.net.impairments.mtu import fragment_wire_sizes
from testbed.net.impairments.outage import OutageSchedule
from testbed.net.impairments.shaper import ConstantRateServer, TraceServer, make_server

__all__ = [
    "JitterDelay",
    "ProbabilityGate",
    "flip_bit",
    "LOSS_MODELS",
    "make_loss",
    "fragment_wire_sizes",
    "OutageSchedule",
    "ConstantRateServer",
    "TraceServer",
    "make_server",
]
