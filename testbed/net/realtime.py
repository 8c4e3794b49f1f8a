"""How the relays' reactor thread is timed: scheduling policy, affinity, memory lock, timers.

The relay's error on a busy host comes from the reactor thread waiting for a
core (CFS lets a CPU-bound neighbour run for milliseconds before the woken
reactor gets its turn) and for the GIL (a Python thread keeps it for up to
``sys.getswitchinterval()``, 5 ms by default). The kernel offers remedies, each
optional here and each recorded with what it did, because a run must say how it
was timed and a refused call (no root, no CAP_SYS_NICE, a container) must not
stop a relay:

- ``sched_fifo_priority``: SCHED_FIFO for the reactor thread, so a woken reactor
  preempts normal-priority work at once;
- ``lock_memory``: ``mlockall`` so a page fault does not stall a fired timer;
- ``cpus``: CPU affinity of the reactor thread;
- ``timerfd``: wait for the next deadline on a timerfd armed with an absolute
  CLOCK_REALTIME time (ctypes: Python 3.11 has no ``os.timerfd_create``) instead
  of select()'s relative timeout;
- ``busy_poll_us``: ``SO_BUSY_POLL`` on every socket the reactor reads;
- ``switch_interval_us``: the interpreter's GIL switch interval, so a packet-log
  or zenoh thread hands the GIL back sooner;
- ``gc_freeze``: ``gc.freeze()`` once the relay is set up, so the cyclic garbage
  collector's full (generation 2) passes no longer walk every module-level object
  of the process: such a pass stopped the relay for 24 ms at 20,000 datagrams/s
  (docs/links.md, Relay timing);
- ``spin_us`` / ``max_spin_share``: how long before a deadline the loop busy-waits,
  and the share of wall time it may spend spinning before it sleeps instead
  (a SCHED_FIFO thread that spins without end starves the host and then meets
  the kernel's RT throttling, 950 ms per 1 s, which would stall it for 50 ms);
- ``release``: who sends a UDP datagram at its egress time. ``python``: a reactor timer
  per deadline, on the reactor thread, so any Python thread holding the GIL delays it;
  ``compiled``: the native release thread of :mod:`testbed.net.fast` (its own SCHED_FIFO
  priority one above the reactor's, the same CPUs, spin and spin bound), which sends without
  the GIL; the model still decides every fate and egress time in Python. ``compiled-tcp``:
  the TCP relay's one-segment records too (measured against the Python path, docs/links.md,
  "The compiled release path": not a gain there, so not in ``rt``). ``compiled-reader``: that,
  and the TCP relay's sockets read by the extension's reader thread (SCHED_FIFO one above the
  release thread), which stamps each read when the kernel has the bytes instead of when the
  reactor gets to them (docs/links.md, "The compiled TCP reader"). Where the extension
  was not built the relay falls back to ``python`` and records why (``release`` in the state).

The settings live in one validated place (:class:`RealtimeConfig`, from YAML or
a preset name); :func:`apply_thread_policy` applies them to the calling thread
and returns a :class:`RealtimeState` that names what took effect and why the
rest did not.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import functools
import gc
import logging
import os
import socket
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.config import read_yaml
from testbed.errors import UserError

log = logging.getLogger(__name__)

# Linux constants the os/socket modules do not all export.
SO_BUSY_POLL = getattr(socket, "SO_BUSY_POLL", 46)
CLOCK_REALTIME = 0
TFD_NONBLOCK = 0o4000
TFD_CLOEXEC = 0o2000000
TFD_TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


@dataclass(frozen=True)
class RealtimeConfig:
    """What the reactor thread asks of the kernel; every mechanism is off by default."""

    sched_fifo_priority: int = 0  # 0: normal scheduling; 1-99: SCHED_FIFO at this priority
    lock_memory: bool = False
    cpus: tuple[int, ...] = ()  # () leaves the affinity as inherited
    timerfd: bool = False
    busy_poll_us: int = 0
    switch_interval_us: float = 0.0  # 0 leaves sys.getswitchinterval() as it is
    gc_freeze: bool = False
    spin_us: float = 150.0
    max_spin_share: float = 1.0  # 1.0: unbounded, the loop as it was before these settings
    # who sends a UDP datagram at its time (module doc); absent from plans written before it: "python"
    release: str = field(default="python", metadata={"absent_ok": True})

    def __post_init__(self) -> None:
        problems = validate_config(self)
        if problems:
            raise ValueError("; ".join(problems))

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cpus"] = list(self.cpus)
        return d


def validate_config(cfg: RealtimeConfig) -> list[str]:
    """Every problem of ``cfg``, each naming its key and what is allowed."""
    problems = []
    if not 0 <= cfg.sched_fifo_priority <= 99:
        problems.append(f"sched_fifo_priority {cfg.sched_fifo_priority}: allowed 0 (off) or 1-99")
    if any(c < 0 for c in cfg.cpus):
        problems.append(f"cpus {list(cfg.cpus)}: allowed CPU numbers >= 0")
    if not 0 <= cfg.busy_poll_us <= 1_000_000:
        problems.append(f"busy_poll_us {cfg.busy_poll_us}: allowed 0-1000000")
    if not 0 <= cfg.switch_interval_us <= 1_000_000:
        problems.append(f"switch_interval_us {cfg.switch_interval_us}: allowed 0 (leave) - 1000000")
    if not 0 <= cfg.spin_us <= 10_000:
        problems.append(f"spin_us {cfg.spin_us}: allowed 0-10000")
    if not 0 < cfg.max_spin_share <= 1:
        problems.append(f"max_spin_share {cfg.max_spin_share}: allowed > 0 and <= 1")
    if cfg.release not in RELEASE_PATHS:
        problems.append(f"release {cfg.release!r}: allowed {', '.join(RELEASE_PATHS)}")
    return problems


#: Who sends a UDP datagram at its egress time (``RealtimeConfig.release``).
RELEASE_PATHS = ("python", "compiled", "compiled-tcp", "compiled-reader")

#: Named configurations for ``--realtime NAME``; a YAML file may name one as its base.
PRESETS: dict[str, RealtimeConfig] = {
    "off": RealtimeConfig(),
    # every mechanism; the spin is bounded to 30 % of the thread's time so that it and the forwarding
    # work stay under the kernel's RT throttling (95 % of each second)
    "rt": RealtimeConfig(sched_fifo_priority=50, lock_memory=True, timerfd=True, busy_poll_us=50,
                         switch_interval_us=200.0, gc_freeze=True, spin_us=150.0, max_spin_share=0.3,
                         release="compiled"),
}
# rt with the TCP relay read by the compiled reader and written by the release thread (docs/links.md,
# "The compiled TCP reader"): ``--variant rt-reader``
PRESETS["rt-reader"] = dataclasses.replace(PRESETS["rt"], release="compiled-reader")

#: The preset every relay of the testbed runs with unless told otherwise (``ldt run``'s links process
#: through the scenario's ``links.realtime``, ``ldt link run --realtime``, ``ldt link bench``): on a
#: busy host the relay at normal priority waits milliseconds for a core (docs/links.md, Relay timing),
#: and the error lands on every latency a run reports. Where the kernel refuses a mechanism the relay
#: runs without it and says so (``RealtimeState``).
DEFAULT_PRESET = "rt"

_TYPES: dict[str, tuple[type, ...]] = {
    "sched_fifo_priority": (int,), "lock_memory": (bool,), "cpus": (list,), "timerfd": (bool,),
    "busy_poll_us": (int,), "switch_interval_us": (int, float), "gc_freeze": (bool,), "spin_us": (int, float),
    "max_spin_share": (int, float), "release": (str,),
}


def config_from_mapping(data: Mapping[str, Any], source: str = "realtime config") -> RealtimeConfig:
    """A validated config from a mapping (a YAML document); errors name ``source`` and the key.

    ``base: NAME`` starts from a preset; the other keys override it.
    """
    if not isinstance(data, Mapping):
        raise UserError(f"{source}: expected a mapping of realtime settings")
    base_name = data.get("base", "off")
    if base_name is False:  # YAML 1.1 reads an unquoted ``base: off`` as false
        base_name = "off"
    if base_name not in PRESETS:
        raise UserError(f"{source}: base {base_name!r}: allowed: {', '.join(PRESETS)}")
    values = PRESETS[base_name].as_dict()
    for key, value in data.items():
        if key == "base":
            continue
        if key not in _TYPES:
            raise UserError(f"{source}: unknown key {key!r}; allowed: base, {', '.join(_TYPES)}")
        kinds = _TYPES[key]
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            raise UserError(f"{source}: {key} {value!r}: expected {' or '.join(k.__name__ for k in kinds)}")
        if key == "cpus" and not all(isinstance(c, int) and not isinstance(c, bool) for c in value):
            raise UserError(f"{source}: cpus {value!r}: expected a list of CPU numbers")
        values[key] = value
    values["cpus"] = tuple(values["cpus"])
    try:
        return RealtimeConfig(**values)
    except ValueError as exc:
        raise UserError(f"{source}: {exc}") from None


def load_config(name_or_path: str | Path) -> RealtimeConfig:
    """A preset name (``off``, ``rt``) or a YAML file of :class:`RealtimeConfig` keys."""
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)]
    path = Path(name_or_path)
    if not path.is_file():
        raise UserError(f"realtime config {name_or_path!r}: no such preset or file; presets: {', '.join(PRESETS)}")
    return config_from_mapping(read_yaml(path) or {}, str(path))


#: Environment variable naming the realtime config (preset or YAML file) of every reactor created
#: without one: ``LDT_REALTIME=rt ldt link run ...``; the links node of ``ldt run`` inherits it.
ENV_VAR = "LDT_REALTIME"


def config_from_env(default: RealtimeConfig) -> RealtimeConfig:
    """The config ``$LDT_REALTIME`` names, else ``default``; a bad value is a UserError naming the variable."""
    value = os.environ.get(ENV_VAR, "").strip()
    if not value:
        return default
    try:
        return load_config(value)
    except UserError as exc:
        raise UserError(f"${ENV_VAR}: {exc}") from None


# ============================================================================ applying


@dataclass
class RealtimeState:
    """What a config did on this thread: mechanism -> "on", "off" or "refused: why"."""

    config: RealtimeConfig
    mechanisms: dict[str, str] = field(default_factory=dict)

    def in_effect(self) -> list[str]:
        return [name for name, state in self.mechanisms.items() if state == "on"]

    def refused(self) -> dict[str, str]:
        return {name: state for name, state in self.mechanisms.items() if state.startswith("refused")}

    def as_dict(self) -> dict[str, Any]:
        return {"config": self.config.as_dict(), "mechanisms": dict(self.mechanisms)}

    def summary(self) -> str:
        on = self.in_effect()
        text = ", ".join(on) if on else "none"
        refused = self.refused()
        if refused:
            text += " (refused: " + ", ".join(f"{k} {v.removeprefix('refused: ')}" for k, v in refused.items()) + ")"
        return text


@functools.cache
def _libc() -> ctypes.CDLL:
    """The C library the process already has loaded (its own symbols, as ``reactor`` does):
    ``ctypes.util.find_library`` runs ``ldconfig`` in a subprocess, 130 ms at every relay start."""
    return ctypes.CDLL(None, use_errno=True)


_PR_SET_TIMERSLACK = 29


def set_timer_slack_ns(slack_ns: int) -> bool:
    """Shrink this thread's timer slack (default 50 us) so sleeps end on time; Linux only."""
    try:
        return _libc().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _why(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return f"refused: {errno.errorcode.get(exc.errno, exc.errno)}"
    return f"refused: {exc}"


def set_fifo(priority: int) -> None:
    """SCHED_FIFO for the calling thread (Linux applies it per thread with pid 0)."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def lock_memory() -> None:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT); raises OSError when refused.

    MCL_ONFAULT (Linux 4.4) locks the pages that are resident and each later one as it is first
    touched, instead of faulting in every mapping of the process at once: that took 110-140 ms in
    a links process on an idle host and 1-2 s on a busy one, at every relay start, against 9 ms,
    and without it each new thread stack (8 MB) would be populated whole. A page once touched
    stays resident either way, which is what a fired timer needs."""
    libc = _libc()
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def unlock_memory() -> None:
    """munlockall(): undo :func:`lock_memory` when the reactor that asked for it ends."""
    _libc().munlockall()


def set_affinity(cpus: tuple[int, ...]) -> None:
    """Pin the calling thread (pid 0) to ``cpus``."""
    os.sched_setaffinity(0, set(cpus))


def apply_thread_policy(cfg: RealtimeConfig) -> RealtimeState:
    """Apply ``cfg`` to the calling thread; never raises for a refused call.

    Each refusal is logged once, as one line, and recorded in the returned state.
    Memory lock, the switch interval and the gc freeze are process-wide; the rest is per thread.
    """
    state = RealtimeState(cfg)
    m = state.mechanisms

    def attempt(name: str, wanted: bool, call, *args: Any) -> None:
        if not wanted:
            m[name] = "off"
            return
        try:
            call(*args)
        except (OSError, ValueError, AttributeError) as exc:
            m[name] = _why(exc)
            log.warning("realtime: %s not in effect (%s); the relay runs without it", name,
                        m[name].removeprefix("refused: "))
        else:
            m[name] = "on"

    attempt("cpu_affinity", bool(cfg.cpus), set_affinity, cfg.cpus)
    attempt("mlockall", cfg.lock_memory, lock_memory)
    attempt("sched_fifo", cfg.sched_fifo_priority > 0, set_fifo, cfg.sched_fifo_priority)
    attempt("switch_interval", cfg.switch_interval_us > 0, sys.setswitchinterval, cfg.switch_interval_us / 1e6)
    attempt("gc_freeze", cfg.gc_freeze, gc.freeze)
    if cfg.timerfd:
        try:
            TimerFd().close()
        except OSError as exc:
            m["timerfd"] = _why(exc)
            log.warning("realtime: timerfd not in effect (%s); select() timeouts instead", m["timerfd"])
        else:
            m["timerfd"] = "on"
    else:
        m["timerfd"] = "off"
    # SO_BUSY_POLL is per socket: the reactor sets it on each reader and records the outcome here
    m["busy_poll"] = "off" if cfg.busy_poll_us == 0 else "pending"
    return state


def reset_thread_policy() -> None:
    """Back to SCHED_OTHER for the calling thread (a reactor that ran in a borrowed thread)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


def set_busy_poll(sock: socket.socket, usec: int) -> str:
    """SO_BUSY_POLL on ``sock``: "on", or "refused: why" (needs CAP_NET_ADMIN above the sysctl)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_BUSY_POLL, usec)
    except OSError as exc:
        return _why(exc)
    return "on"


# ============================================================================ timerfd


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class TimerFd:
    """A non-blocking CLOCK_REALTIME timerfd armed at absolute times; readable once it expired.

    An absolute deadline does not drift by the time between computing a timeout
    and entering the wait, and a select() on the descriptor wakes at it.
    """

    def __init__(self) -> None:
        self._libc = _libc()
        self._libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        self._libc.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec),
                                               ctypes.c_void_p]
        fd = self._libc.timerfd_create(CLOCK_REALTIME, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))
        self.fd = fd
        self._spec = _Itimerspec()
        self._lock = threading.Lock()

    def fileno(self) -> int:
        return self.fd

    def arm(self, deadline_ns: int) -> None:
        """Expire at ``deadline_ns`` (time.time_ns clock); a time in the past expires at once."""
        spec = self._spec
        spec.it_value.tv_sec, spec.it_value.tv_nsec = divmod(max(deadline_ns, 1), 1_000_000_000)
        if self._libc.timerfd_settime(self.fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, os.strerror(err))

    def disarm(self) -> None:
        spec = _Itimerspec()
        self._libc.timerfd_settime(self.fd, 0, ctypes.byref(spec), None)

    def drain(self) -> int:
        """Expirations since the last drain (0 if none); clears readability."""
        try:
            return int.from_bytes(os.read(self.fd, 8), sys.byteorder)
        except (BlockingIOError, InterruptedError):
            return 0

    def close(self) -> None:
        with self._lock:
            if self.fd >= 0:
                os.close(self.fd)
                self.fd = -1
