"""Socket plumbing shared by the relays: address parsing, buffers, kernel receive stamps."""

from __future__ import annotations

import socket
import struct
import threading
import time

from testbed.errors import UserError

Address = tuple[str, int]

# Linux values; the socket module does not export all of them.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_SNDBUFFORCE = getattr(socket, "SO_SNDBUFFORCE", 32)
ANCILLARY_BYTES = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
#: largest UDP payload over IPv4 (65535 - 20 - 8).
MAX_DATAGRAM = 65507
RELAY_BUFFER_BYTES = 8 * 1024 * 1024

_TS = struct.Struct("qq")
_U32 = struct.Struct("I")


def parse_address(text: str, what: str = "address") -> Address:
    """``host:port`` -> (host, port), or a one-line error naming the bad part."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise UserError(f"{what} {text!r}: expected host:port, e.g. 127.0.0.1:7447")
    try:
        port = int(port_text)
    except ValueError:
        raise UserError(f"{what} {text!r}: port {port_text!r} is not a number; allowed: 0-65535") from None
    if not 0 <= port <= 65535:
        raise UserError(f"{what} {text!r}: port {port} is out of range; allowed: 0-65535")
    return host.strip("[]"), port


def parse_mapping(text: str, flag: str) -> tuple[Address, Address]:
    """``LISTEN=TARGET`` as two addresses."""
    listen, sep, target = text.partition("=")
    if not sep:
        raise UserError(f"{flag} {text!r}: expected LISTEN=TARGET, e.g. 127.0.0.1:7447=127.0.0.1:7448")
    return parse_address(listen, f"{flag} listen address"), parse_address(target, f"{flag} target address")


def grow_buffers(sock: socket.socket, nbytes: int = RELAY_BUFFER_BYTES) -> None:
    """Large socket buffers so bursts queue in the emulator, not in a kernel drop.

    As root the *FORCE options pass net.core.rmem_max; otherwise the kernel caps it.
    """
    for force, plain in ((SO_RCVBUFFORCE, socket.SO_RCVBUF), (SO_SNDBUFFORCE, socket.SO_SNDBUF)):
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, nbytes)
        except OSError:
            try:
                sock.setsockopt(socket.SOL_SOCKET, plain, nbytes)
            except OSError:
                pass


_stamping_lock = threading.Lock()
_stamping_holder: socket.socket | None = None
_stamping_seen = False


def keep_kernel_stamping(timeout: float = 2.0) -> bool:
    """Keep the kernel stamping every packet it receives, from before this process's first measured one.

    Linux stamps arriving packets only while some socket on the host asks for stamps, and the first
    socket to ask switches stamping on later, from a kernel worker. Until then a TCP read has no stamp
    and a UDP read is stamped when it is read, not when it arrived: the first packets of a link would
    be timed by the relay's loop (on this VM, half of the first reads after switching on). So once per
    process a socket that asks for stamps is held open for good, and a datagram is sent to itself
    over loopback until it comes back stamped before it was read. False if that did not happen within
    ``timeout`` (no loopback, e.g. a namespace whose ``lo`` is down): stamping then starts when the
    kernel gets to it, and the relays count each read without a kernel stamp.
    """
    global _stamping_holder, _stamping_seen
    with _stamping_lock:
        if _stamping_holder is not None:
            return _stamping_seen
        # the holder is never bound, so it takes no packet from anyone; the probe is closed after
        _stamping_holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _stamping_holder.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                probe.bind(("127.0.0.1", 0))
                probe.settimeout(0.5)
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline:
                    probe.sendto(b"stamp?", probe.getsockname())
                    time.sleep(0.001)  # a stamp taken on arrival is then older than the read
                    read_at = time.time_ns()
                    _, ancdata, _, _ = probe.recvmsg(16, ANCILLARY_BYTES)
                    if parse_ancillary(ancdata, read_at)[0] < read_at:
                        _stamping_seen = True
                        break
            except OSError:
                pass
        return _stamping_seen


def enable_rx_stamps(sock: socket.socket) -> None:
    """Ask the kernel for each packet's arrival time and, for a datagram socket, its drop counter."""
    keep_kernel_stamping()
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError:
        pass


def parse_ancillary(ancdata: list, fallback_ns: int) -> tuple[int, int]:
    """(arrival ns, cumulative kernel drops or -1) from recvmsg's ancillary data."""
    t_ns = fallback_ns
    drops = -1
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET:
            if kind == SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = _TS.unpack_from(data)
                t_ns = sec * 1_000_000_000 + nsec
            elif kind == SO_RXQ_OVFL and len(data) >= 4:
                drops = _U32.unpack_from(data)[0]
    return t_ns, drops


def bind_udp(address: Address) -> socket.socket:
    family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot listen on udp {address[0]}:{address[1]}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    grow_buffers(sock)
    enable_rx_stamps(sock)
    return sock


def listen_tcp(address: Address, backlog: int = 128) -> socket.socket:
    family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
        sock.listen(backlog)
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot listen on tcp {address[0]}:{address[1]}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    return sock


def format_address(address: Address) -> str:
    return f"{address[0]}:{address[1]}"
