"""IPv4 fragmentation of a UDP datagram larger than the link MTU (RFC 791)."""

from __future__ import annotations

IPV4_HEADER_BYTES = 20
UDP_HEADER_BYTES = 8


def fragment_wire_sizes(payload_bytes: int, mtu: int) -> list[int]:
    """IP packet sizes of the fragments carrying a UDP datagram of ``payload_bytes``.

    Every fragment but the last carries the largest multiple of 8 bytes that fits
    in ``mtu - 20``; each carries its own 20-byte IP header.
    """
    data = payload_bytes + UDP_HEADER_BYTES
    if data + IPV4_HEADER_BYTES <= mtu:
        return [data + IPV4_HEADER_BYTES]
    per_fragment = (mtu - IPV4_HEADER_BYTES) // 8 * 8
    full, rest = divmod(data, per_fragment)
    sizes = [per_fragment + IPV4_HEADER_BYTES] * full
    if rest:
        sizes.append(rest + IPV4_HEADER_BYTES)
    return sizes
