"""Loopback peers for relay tests: UDP and TCP echo servers that stop cleanly."""

from __future__ import annotations

import os
import socket
import threading

import pytest

from testbed.net.profile import parse_profile
from testbed.net.sockets import keep_kernel_stamping


def make_profile(name: str = "test", **both) -> object:
    """A profile from keyword blocks, e.g. make_profile(delay={"base_ms": 2.0})."""
    return parse_profile({"name": name, "both": both or {"mtu": 1500}})


class UdpEcho:
    """Replies to every datagram with the same bytes; remembers who sent what."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.peers: set[tuple[str, int]] = set()
        self.received = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.peers.add(peer)
            self.received += 1
            self.sock.sendto(data, peer)

    def close(self) -> None:
        self._stop = True
        self._thread.join()
        self.sock.close()


class TcpEcho:
    """Echoes each connection's bytes back; closes its side when the client half-closes."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.connections = 0
        self._stop = False
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._run, daemon=True)
        self._accept.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    @staticmethod
    def _serve(conn: socket.socket) -> None:
        conn.settimeout(10)
        with conn:
            try:
                while True:
                    data = conn.recv(1 << 16)
                    if not data:
                        conn.shutdown(socket.SHUT_WR)
                        return
                    conn.sendall(data)
            except OSError:
                return

    def close(self) -> None:
        self._stop = True
        self._accept.join()
        self.sock.close()
        for t in self._threads:
            t.join(timeout=5)


@pytest.fixture
def udp_echo():
    echo = UdpEcho()
    yield echo
    echo.close()


@pytest.fixture
def tcp_echo():
    echo = TcpEcho()
    yield echo
    echo.close()


def open_fds() -> set[int]:
    return {int(fd) for fd in os.listdir("/proc/self/fd")}


@pytest.fixture
def no_leaks():
    """Fails the test if it leaves a file descriptor or a thread behind.

    The socket that keeps the kernel stamping packets is held for the process's life, on purpose.
    """
    keep_kernel_stamping()
    before_fds = open_fds()
    before_threads = set(threading.enumerate())
    yield
    leaked_threads = [t for t in threading.enumerate() if t not in before_threads and t.is_alive()]
    for t in leaked_threads:
        t.join(timeout=2)
    leaked_threads = [t.name for t in leaked_threads if t.is_alive()]
    assert not leaked_threads, f"threads left running: {leaked_threads}"
    leaked = open_fds() - before_fds
    # /proc listing itself may show a transient descriptor; anything else is a leak
    leaked = {fd for fd in leaked if os.path.exists(f"/proc/self/fd/{fd}")}
    assert not leaked, f"descriptors left open: {[os.readlink(f'/proc/self/fd/{fd}') for fd in leaked]}"
