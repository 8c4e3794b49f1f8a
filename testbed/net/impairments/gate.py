"""Per-packet probability gates (duplication, corruption, reordering) and the bit flip."""

from __future__ import annotations

from testbed.net.rng import UniformStream


class ProbabilityGate:
    """True with probability p; draws nothing when p == 0 so other streams stay aligned."""

    __slots__ = ("p", "stream")

    def __init__(self, p: float, stream: UniformStream) -> None:
        self.p = p
        self.stream = stream

    def hit(self) -> bool:
        return self.p > 0.0 and self.stream.next() < self.p


def flip_bit(payload: bytes, bit: int) -> bytes:
    """``payload`` with one bit inverted (netem's corruption: a single random bit error)."""
    data = bytearray(payload)
    data[bit >> 3] ^= 0x80 >> (bit & 7)
    return bytes(data)
