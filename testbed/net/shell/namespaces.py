"""A set of network namespaces joined by veth wires on a bridge and by TUN pairs: hosts of a run.

``ldt link shell`` makes one namespace and one TUN pair; ``ldt run --isolation netns``
(``testbed.nodes.isolation``) needs many: one per node, a plain network between some of them
(the harness: the world bus), and for each emulated link a TUN device in each of the two
namespaces it joins, whose packets the link model forwards (``testbed.net.shell.forwarder``).
This module makes and unmakes such a set; it knows nothing of nodes or runs, so the same calls
place nodes on a few namespace "hosts" with routers between them.

Nothing outlives the process that made the set, even after a ``kill -9``: a namespace here is
held by a file descriptor of this process (never bind-mounted, never named under
``/var/run/netns``), so it goes when the last descriptor and the last process in it go; a veth
pair goes with either of its namespaces; a TUN device is not persistent, so it goes with the
last descriptor on it. A process started in a namespace (``NamespaceSet.enter_argv``) must
itself die with its parent (the nodes do: ``testbed.nodes.runtime.die_with_parent``).

Namespaces are made and entered on the calling thread only (``unshare``/``setns`` act on one
thread), and the thread goes back to where it was before the call returns.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import shutil
import socket
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from testbed.errors import UserError
from testbed.net.shell import netns

__all__ = ["NamespaceSet", "TunPair", "missing_privileges", "namespaces_alive"]

#: the longest device name the kernel takes (IFNAMSIZ - 1)
IFNAMSIZ = 15


def missing_privileges() -> str | None:
    """Why namespaces cannot be made here, in one line; None when they can."""
    if os.geteuid() != 0:
        return ("network namespaces need root (and /dev/net/tun); run with sudo, or use the socket relays "
                "(the default isolation), which need none")
    if not os.path.exists("/dev/net/tun"):
        return "network namespaces with emulated links need /dev/net/tun (modprobe tun), which this host lacks"
    missing = [tool for tool in ("nsenter", "setpriv") if shutil.which(tool) is None]
    if missing:
        return f"starting processes in network namespaces needs {' and '.join(missing)} (util-linux), not found"
    return None


@dataclass(frozen=True)
class TunPair:
    """One emulated link's two TUN devices: ``inside`` (the connecting side) and ``outside``."""

    name: str
    inside_ns: str
    outside_ns: str
    inside_dev: str
    outside_dev: str
    inside_addr: str
    outside_addr: str
    inside_fd: int
    outside_fd: int


class NamespaceSet:
    """Named network namespaces, held by descriptors of this process; ``close()`` lets them go."""

    def __init__(self) -> None:
        self._fds: dict[str, int] = {}
        self._inodes: dict[str, int] = {}
        self._loose: list[int] = []  # TUN descriptors not yet handed over
        self._home = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)

    # ------------------------------------------------------------------ namespaces

    def add(self, name: str) -> int:
        """A new network namespace ``name`` with its loopback up; its descriptor."""
        if name in self._fds:
            raise ValueError(f"namespace {name!r} exists")
        try:
            netns.unshare(netns.CLONE_NEWNET)
        except OSError as exc:
            raise UserError(f"this host refuses a new network namespace ({exc.strerror})") from None
        try:
            fd = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
            self._fds[name] = fd
            self._inodes[name] = os.fstat(fd).st_ino
            nl = netns.NetlinkConfig()
            try:
                nl.loopback_up()
            finally:
                nl.close()
        finally:
            netns.setns(self._home, netns.CLONE_NEWNET)
        return fd

    @property
    def names(self) -> list[str]:
        return list(self._fds)

    def fd(self, name: str) -> int:
        return self._fds[name]

    def inodes(self) -> dict[str, int]:
        """Each namespace's inode (``net:[N]``): how a leftover is found (``namespaces_alive``)."""
        return dict(self._inodes)

    @contextlib.contextmanager
    def inside(self, name: str) -> Iterator[None]:
        """The calling thread in namespace ``name`` for the block, then back where it was (blocks nest)."""
        back = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
        try:
            netns.setns(self._fds[name], netns.CLONE_NEWNET)
            try:
                yield
            finally:
                netns.setns(back, netns.CLONE_NEWNET)
        finally:
            os.close(back)

    def enter_argv(self, name: str, argv: list[str], death_signal: str | None = "TERM") -> tuple[list[str], int]:
        """``argv`` run in namespace ``name`` (``nsenter``; pass the descriptor on with ``pass_fds``),
        and that descriptor. ``death_signal``: the process gets it when its parent dies, from its first
        instruction on (``setpriv --pdeathsig``; it survives the exec): a process still loading its code
        when its parent is killed would otherwise hold the namespace for as long as its imports take."""
        fd = self._fds[name]
        death = ["setpriv", f"--pdeathsig={death_signal}"] if death_signal else []
        return ["nsenter", f"--net=/proc/self/fd/{fd}", "--", *death, *argv], fd

    # ------------------------------------------------------------------ wires

    def bridge(self, hub: str, members: Mapping[str, str], prefixlen: int, device: str = "h0") -> dict[str, str]:
        """A bridge in ``hub`` and a veth wire from it to each member namespace, whose end (``device``)
        gets the member's address (``members``: namespace -> address, all in one /``prefixlen``).
        Returns namespace -> its wire device's name."""
        if hub not in self._fds:
            self.add(hub)
        out = {}
        with self.inside(hub):
            nl = netns.NetlinkConfig()
            try:
                nl.ipr.link("add", ifname="br0", kind="bridge")
                br = nl.index("br0")
                nl.ipr.link("set", index=br, state="up")
                for k, (member, address) in enumerate(members.items()):
                    hub_end, tmp = f"v{k}", f"t{k}"
                    nl.ipr.link("add", ifname=hub_end, kind="veth", peer=tmp)
                    nl.ipr.link("set", index=nl.index(tmp), net_ns_fd=self._fds[member])
                    netns.sysctl(f"net/ipv6/conf/{hub_end}/disable_ipv6", "1")
                    nl.ipr.link("set", index=nl.index(hub_end), master=br, state="up")
                    with self.inside(member):
                        ml = netns.NetlinkConfig()
                        try:
                            i = ml.index(tmp)
                            ml.ipr.link("set", index=i, ifname=device)
                            netns.sysctl(f"net/ipv6/conf/{device}/disable_ipv6", "1")
                            ml.ipr.addr("add", index=i, address=address, prefixlen=prefixlen)
                            ml.ipr.link("set", index=i, state="up")
                        finally:
                            ml.close()
                    out[member] = device
            finally:
                nl.close()
        return out

    def add_route(self, name: str, destination: str, device: str, gateway: str | None = None) -> None:
        """In namespace ``name``, route ``destination`` (a prefix) out of ``device`` (through ``gateway``,
        an address on that device's network, when given)."""
        with self.inside(name):
            nl = netns.NetlinkConfig()
            try:
                extra = {"gateway": gateway} if gateway else {}
                nl.ipr.route("add", dst=destination, oif=nl.index(device), **extra)
            finally:
                nl.close()

    def address(self, name: str, device: str, address: str, prefixlen: int) -> None:
        """In namespace ``name``, one more address on ``device`` (a bridge's own address: the hub as a host)."""
        with self.inside(name):
            nl = netns.NetlinkConfig()
            try:
                nl.ipr.addr("add", index=nl.index(device), address=address, prefixlen=prefixlen)
            finally:
                nl.close()

    def forwarding(self, name: str) -> None:
        """Namespace ``name`` forwards IPv4 between its devices (a router; nothing else does)."""
        with self.inside(name):
            netns.sysctl("net/ipv4/ip_forward", "1")

    def tun_pair(self, name: str, inside_ns: str, outside_ns: str, inside_dev: str, outside_dev: str,
                 block: ipaddress.IPv4Network, mtu: tuple[int, int] = (1500, 1500), offload: bool = True) -> TunPair:
        """An emulated link's two TUN devices: ``inside_dev`` in ``inside_ns`` with address block+2,
        ``outside_dev`` in ``outside_ns`` with block+1, point to point (each routes the other's /32
        through its device, and nothing else). ``mtu``: (inside, outside), the up and down
        directions' MTU. The descriptors stay this set's until ``handed_over``."""
        for dev in (inside_dev, outside_dev):
            if len(dev) > IFNAMSIZ:
                raise ValueError(f"device name {dev!r} is longer than {IFNAMSIZ}")
        ends = netns.Block(block)
        fds = []
        for ns, dev, local, peer, m in ((inside_ns, inside_dev, ends.inside, ends.outside, mtu[0]),
                                        (outside_ns, outside_dev, ends.outside, ends.inside, mtu[1])):
            with self.inside(ns):
                fd = netns.open_tun(dev, offload)
                self._loose.append(fd)
                fds.append(fd)
                nl = netns.NetlinkConfig()
                try:
                    idx = nl.prepare(dev, m, forwarding=None)
                    nl.address(idx, local, peer)
                finally:
                    nl.close()
        return TunPair(name, inside_ns, outside_ns, inside_dev, outside_dev, ends.inside, ends.outside, *fds)

    def handed_over(self, fds: list[int]) -> None:
        """Close this set's copies of TUN descriptors another process now holds (the devices stay as
        long as that process does)."""
        for fd in fds:
            if fd in self._loose:
                self._loose.remove(fd)
                os.close(fd)

    # ------------------------------------------------------------------ what is there

    def devices(self, name: str) -> dict[str, dict[str, int]]:
        """Namespace ``name``'s devices with their byte and packet counters (loopback left out)."""
        out = {}
        with self.inside(name):
            nl = netns.NetlinkConfig()
            try:
                for link in nl.ipr.get_links():
                    dev = link.get_attr("IFLA_IFNAME")
                    if dev == "lo":
                        continue
                    stats = link.get_attr("IFLA_STATS64") or {}
                    out[dev] = {k: int(stats.get(k, 0)) for k in ("rx_bytes", "tx_bytes", "rx_packets",
                                                                   "tx_packets", "tx_dropped")}
            finally:
                nl.close()
        return out

    def routes(self, name: str) -> list[tuple[str, str]]:
        """Namespace ``name``'s IPv4 routes of the main table: (destination prefix, device)."""
        out = []
        with self.inside(name):
            nl = netns.NetlinkConfig()
            try:
                names = {link["index"]: link.get_attr("IFLA_IFNAME") for link in nl.ipr.get_links()}
                for route in nl.ipr.get_routes(family=socket.AF_INET, table=254):
                    dst = route.get_attr("RTA_DST") or "0.0.0.0"
                    out.append((f"{dst}/{route['dst_len']}", names.get(route.get_attr("RTA_OIF"), "?")))
            finally:
                nl.close()
        return out

    def close(self) -> None:
        """Close every descriptor: each namespace goes once no process is left in it."""
        for fd in [*self._loose, *self._fds.values()]:
            try:
                os.close(fd)
            except OSError:
                pass
        self._loose.clear()
        self._fds.clear()
        if self._home >= 0:
            os.close(self._home)
            self._home = -1

    def __enter__(self) -> NamespaceSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def namespaces_alive(inodes: Mapping[str, int] | list[int]) -> dict[int, list[str]]:
    """Which of these namespaces something still holds: inode -> the holders (``PID`` in it, or
    ``PID fd N`` with a descriptor on it). Empty when every one is gone."""
    wanted = set(inodes.values() if isinstance(inodes, Mapping) else inodes)
    found: dict[int, list[str]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            ino = os.stat(f"/proc/{entry}/ns/net").st_ino
            if ino in wanted:
                found.setdefault(ino, []).append(entry)
        except OSError:
            continue
        try:
            fds = os.listdir(f"/proc/{entry}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{entry}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("net:["):
                ino = int(target[5:-1])
                if ino in wanted:
                    found.setdefault(ino, []).append(f"{entry} fd {fd}")
    return found
