"""The run's bus credentials: a CA made per run, each node's certificate and password, and the
folder outside the run folder that holds their private halves (``RunSecrets``).

Why a CA per run: a run's zenoh endpoints take only that run's own nodes (``bus``: mutual TLS on
every TCP endpoint, user/password on every session, access control per role). Staging makes an
ECDSA P-256 CA with ``cryptography``, issues one certificate per node identity (CN and SAN say who
and where: ``rsu.rsu-1`` at 127.0.0.1/localhost), valid only for the run's length plus an hour, and
drops the CA's private key at once: it never touches a disk, and nothing can be issued later.

Names: ``<role>.<node id>`` (``world.world-rsu-1``, ``links.links``, ``cloud.cloud``,
``rsu.rsu-1``, ``cav.cav-1``: a CAV process, which may host several CAVs; ``router.a``: the zenoh
router of namespace host ``a``, ``testbed.nodes.hosts``, whose certificate alone also names the
router's own addresses). The same name is the
certificate's CN and the zenoh user name; zenoh's dictionary file is ``user:password`` per line,
so a user name may hold no ``:`` (zenoh 1.10 refused every session of a ``rsu:rsu-1``).

Where things live: certificates are public and go to the run folder (``RUN/keys/bus/``). Private
keys, passwords and each listener's zenoh password dictionary (only the nodes that listener admits,
from ``bus.access_control``, at ``bus.stage_bus``) never touch a file system in ``ldt run``: staging
makes them in the orchestrator's memory (``MemorySecrets``), and each node gets its own, and nothing
else, over an inherited ``AF_UNIX`` socket (``hand_over``; its descriptor's number in
``SECRETS_FD_ENV``: never a path, never argv or the environment). The node first makes itself
non-dumpable (``seal_process``: ``prctl(PR_SET_DUMPABLE, 0)``, so a process of the same user, not
root, can neither ptrace it nor open its ``/proc/<pid>/{mem,fd,environ}``), then reads the socket
(``take_node_secrets``) and keeps what it got in memory (``NodeSecrets``). zenoh takes it inline:
TLS keys and certificates as its ``*_base64`` settings, the password as ``usrpwd``'s ``password``;
only the listener's dictionary must be a file for zenoh (``usrpwd/dictionary_file``), so it is a
``memfd`` read at ``/proc/self/fd/<n>`` (``bus``): memory, reachable only through the sealed
process's own ``/proc``. A socket, unlike a pipe, cannot be reopened through ``/proc/<pid>/fd``
either, so the bytes in flight are no easier to reach than the process. An RSU that re-executes
itself after a freeze hands its secrets to its next life the same way (``handover_env``).

``RunSecrets`` is the older home, a 0700 folder per run under ``$XDG_RUNTIME_DIR`` (else
``/dev/shm``, else the temp folder), never under the run folder: ``ldt node bench`` and tests that
stage a bus of their own keep theirs there, and a run makes one too (beside the sockets) only when
``SECRETS_BASE_ENV`` is set, for a test that plays a node of the run from outside. It is removed
when its run ends, however it ends; the folder of a run whose orchestrator died (``kill -9``) is
swept by the next run, by its owner's pid and start time, as ``bus.reserve_ports`` does with ports.

Who this keeps out: processes of other users, and (with the socket hand-over) processes of the same
user that are not root. Root can read any process's memory: the host's root is the trust boundary
(docs/security.md).
"""

from __future__ import annotations

import atexit
import base64
import ctypes
import datetime as _dt
import ipaddress
import json
import os
import re
import secrets as _secrets
import shutil
import socket
import tempfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from testbed.runs.plan import Plan

__all__ = ["RunSecrets", "MemorySecrets", "NodeSecrets", "Credentials", "SECRETS_BASE_ENV", "SECRETS_FD_ENV",
           "secrets_base", "sweep", "identity_name", "node_identities", "issue", "load_credentials", "credentials",
           "proc_start", "identity_secrets", "hand_over", "seal_process", "take_node_secrets", "node_secrets",
           "handover_env"]

#: overrides where the runs' secrets folders are made (tests); set, ``ldt run`` also keeps its secrets there
SECRETS_BASE_ENV = "LDT_SECRETS_BASE"
#: the number of the inherited descriptor a node reads its secrets from (``hand_over``); the number is no secret
SECRETS_FD_ENV = "LDT_SECRETS_FD"
#: what a node's secrets start with on their socket: then 8 digits of length, then JSON
BUNDLE_MAGIC = b"LDT-NODE-SECRETS-1\n"
#: the most a node reads from its secrets socket
BUNDLE_MAX_BYTES = 1 << 20
#: the file in a secrets folder that names its owner: ``pid start``
OWNER_FILE = "owner"
#: zenoh's user/password dictionary of the listener ``<name>`` in a secrets folder: the names it admits
DICTIONARY_FILE = "users.{}.txt"
#: a secrets folder without an owner file is left alone this long (it is being made)
_YOUNG_S = 60.0
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,120}")
#: ``router``: the zenoh router of a namespace host (``testbed.nodes.hosts``; ``router.<host>``)
ROLES = ("world", "links", "cloud", "rsu", "cav", "tap", "router")


def proc_start(pid: int) -> int | None:
    """The start time of ``pid`` (clock ticks after boot), which tells it from a later process that
    got the same pid; None when there is no such process (or no /proc)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return None if fields[0] in ("Z", "X") else int(fields[19])  # a zombie holds nothing
    except (OSError, IndexError, ValueError):
        return None


def secrets_base() -> Path:
    """The folder (0700, this user's) under which each run makes its secrets folder."""
    env = os.environ.get(SECRETS_BASE_ENV)
    if env:
        root = Path(env)
    else:
        xdg = os.environ.get("XDG_RUNTIME_DIR")
        if xdg and os.path.isdir(xdg) and os.access(xdg, os.W_OK):
            root = Path(xdg)
        elif os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
            root = Path("/dev/shm")  # memory only: a key never reaches a disk
        else:
            root = Path(tempfile.gettempdir())
    base = root / f"ldt-secrets-{os.getuid()}"
    base.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = base.lstat()
    if not base.is_dir() or base.is_symlink() or st.st_uid != os.getuid():
        raise PermissionError(f"{base}: not a folder of this user; secrets are not kept there")
    if st.st_mode & 0o077:
        os.chmod(base, 0o700)
    return base


def _owner_dead(folder: Path) -> bool:
    try:
        pid, start = (int(x) for x in (folder / OWNER_FILE).read_text(encoding="ascii").split())
    except FileNotFoundError:
        try:
            return time.time() - folder.stat().st_mtime > _YOUNG_S
        except OSError:
            return False
    except (OSError, ValueError):
        return True
    return proc_start(pid) != start


def sweep(base: Path | None = None) -> list[Path]:
    """Remove the secrets folders of runs whose owner is dead (a ``kill -9``'d orchestrator's);
    the folders removed."""
    base = base or secrets_base()
    gone = []
    for folder in base.iterdir():
        if folder.is_dir() and not folder.is_symlink() and _owner_dead(folder):
            shutil.rmtree(folder, ignore_errors=True)
            gone.append(folder)
    return gone


class RunSecrets:
    """One run's 0700 folder for private keys and passwords, outside its run folder.

    ``create`` makes it (and sweeps the folders of dead runs); ``remove`` deletes it (safe to call
    twice; also at this process's exit, a backstop for a path that forgot). Nodes open the
    run's folder with ``of(plan)``."""

    def __init__(self, path: Path, owned: bool = False) -> None:
        self.dir = Path(path)
        self._owned = owned

    @classmethod
    def create(cls, label: str = "run", base: Path | None = None) -> RunSecrets:
        base = base or secrets_base()
        sweep(base)
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", label)[:40] or "run"
        path = Path(tempfile.mkdtemp(prefix=f"{safe}-", dir=base))  # mkdtemp: 0700, a fresh name
        me = os.getpid()
        (path / OWNER_FILE).write_text(f"{me} {proc_start(me) or 0}\n", encoding="ascii")
        out = cls(path, owned=True)
        atexit.register(out.remove)
        return out

    @classmethod
    def of(cls, plan: Plan) -> RunSecrets:
        """The secrets folder the plan names (a node's view); refused when the plan has none."""
        if not plan.secrets_dir:
            raise FileNotFoundError(f"{plan.source}: secrets_dir: the plan names no secrets folder")
        return cls(Path(plan.secrets_dir))

    def path(self, name: str) -> Path:
        """Where the secret ``name`` lives (a plain file name: no folders, no leading dot)."""
        return self.dir / _check_name(name)

    def write(self, name: str, data: bytes) -> Path:
        """Write the secret ``name`` (0600; an existing one is refused: secrets are made once)."""
        p = self.path(name)
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return p

    def read(self, name: str) -> bytes:
        """The secret ``name`` (FileNotFoundError naming its path when it is not there)."""
        return self.path(name).read_bytes()

    @property
    def label(self) -> str:
        """What tells this run's secrets from another's (the CA's OU): the folder's name."""
        return self.dir.name

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> RunSecrets:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


def _check_name(name: str) -> str:
    if not _NAME_RE.fullmatch(name) or name == OWNER_FILE:
        raise ValueError(f"secret name {name!r}: letters, digits, '.', '-', '_' only, not {OWNER_FILE!r}")
    return name


class MemorySecrets:
    """One run's private keys and passwords in the orchestrator's memory only: staging writes them
    here as it would to ``RunSecrets`` (``write``), and each node gets its own share over a socket
    (``bundle``, ``hand_over``). ``dir`` is None: there is no folder."""

    dir = None

    def __init__(self, label: str = "run") -> None:
        self.label = re.sub(r"[^A-Za-z0-9_.-]", "_", label)[:40] or "run"
        self._data: dict[str, bytes] = {}

    def write(self, name: str, data: bytes) -> Path:
        """Keep the secret ``name`` (refused if it exists: secrets are made once); its name as a Path."""
        if _check_name(name) in self._data:
            raise FileExistsError(f"secret {name}: made once, not overwritten")
        self._data[name] = bytes(data)
        return Path(name)

    def read(self, name: str) -> bytes:
        try:
            return self._data[_check_name(name)]
        except KeyError:
            raise FileNotFoundError(f"secret {name}: not among this run's secrets") from None

    def names(self) -> list[str]:
        return sorted(self._data)

    def bundle(self, names: Iterable[str]) -> bytes:
        """The secrets ``names`` (those of them there are), as one node receives them."""
        picked = {n: base64.b64encode(self._data[n]).decode("ascii") for n in names if n in self._data}
        body = json.dumps({"label": self.label, "secrets": picked}, sort_keys=True).encode("ascii")
        return BUNDLE_MAGIC + f"{len(body):08d}".encode("ascii") + body

    def remove(self) -> None:
        """Forget every secret (the run ended)."""
        self._data.clear()


class NodeSecrets:
    """What a node received from its orchestrator (``take_node_secrets``), in its memory only. The
    received bytes are kept whole (``raw``): an RSU that re-executes itself hands them over again."""

    dir = None

    def __init__(self, raw: bytes) -> None:
        head = len(BUNDLE_MAGIC) + 8
        if not raw.startswith(BUNDLE_MAGIC) or not raw[len(BUNDLE_MAGIC):head].isdigit():
            raise ValueError("node secrets: not a bundle of the orchestrator's")
        n = int(raw[len(BUNDLE_MAGIC):head])
        if len(raw) != head + n:
            raise ValueError(f"node secrets: {len(raw) - head} bytes where the bundle says {n}")
        body = json.loads(raw[head:])
        self.raw = raw
        self.label = str(body.get("label", ""))
        self._data = {k: base64.b64decode(v) for k, v in body["secrets"].items()}

    def read(self, name: str) -> bytes:
        try:
            return self._data[name]
        except KeyError:
            raise FileNotFoundError(f"secret {name}: not among the secrets this node was given") from None

    def names(self) -> list[str]:
        return sorted(self._data)


def identity_secrets(name: str) -> list[str]:
    """The secrets of bus identity ``name`` that its node needs: its key, its password, its listeners'
    dictionary (what ``issue`` writes for it)."""
    return [f"{name}.key", f"{name}.pwd", DICTIONARY_FILE.format(name)]


def hand_over(bundle: bytes) -> int:
    """A descriptor (inheritable) of a socket that holds ``bundle`` and then ends: the child that
    inherits it reads its secrets from it (``take_node_secrets``). The caller passes it to the child
    (``pass_fds``, ``SECRETS_FD_ENV``) and closes its own copy after the start. A socket, unlike a
    pipe, cannot be opened again through ``/proc/<pid>/fd/<n>``."""
    if len(bundle) > BUNDLE_MAX_BYTES:
        raise ValueError(f"node secrets of {len(bundle)} B: more than {BUNDLE_MAX_BYTES}")
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        mine.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, max(len(bundle) * 2, 65536))
        mine.sendall(bundle)  # queued at the other end: the reader finds it all, then the end
    finally:
        mine.close()
    fd = theirs.detach()
    os.set_inheritable(fd, True)
    return fd


#: prctl(2)'s PR_SET_DUMPABLE
_PR_SET_DUMPABLE = 4


def seal_process() -> bool:
    """Make this process non-dumpable: a process of the same user that is not root can no longer
    ptrace it nor open its ``/proc/<pid>/{mem,fd/*,environ,maps}`` (their owner becomes root). No core
    dump either. False where the call is not there (not Linux)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


_NODE: NodeSecrets | None = None


def take_node_secrets() -> NodeSecrets | None:
    """The secrets this node process was handed (``SECRETS_FD_ENV``), read once: the process is sealed
    first (``seal_process``), the socket read to its end and closed, the variable dropped. None when
    it was handed none (an open bus, a test's helper)."""
    global _NODE
    raw_fd = os.environ.pop(SECRETS_FD_ENV, "")
    if not raw_fd:
        return _NODE
    if not raw_fd.isdigit():
        raise ValueError(f"{SECRETS_FD_ENV}={raw_fd[:20]!r}: not a descriptor number")
    seal_process()
    chunks, n = [], 0
    with socket.socket(fileno=int(raw_fd)) as s:
        while n <= BUNDLE_MAX_BYTES:
            b = s.recv(65536)
            if not b:
                break
            chunks.append(b)
            n += len(b)
    if n > BUNDLE_MAX_BYTES:
        raise ValueError(f"node secrets: more than {BUNDLE_MAX_BYTES} B on descriptor {raw_fd}")
    _NODE = NodeSecrets(b"".join(chunks))
    return _NODE


def node_secrets() -> NodeSecrets | None:
    """What ``take_node_secrets`` received in this process (None: nothing)."""
    return _NODE


def handover_env() -> dict[str, str]:
    """For a node that replaces itself (``os.execve``): its secrets on a fresh inheritable socket and the
    variable that names it; {} when it holds none."""
    if _NODE is None:
        return {}
    return {SECRETS_FD_ENV: str(hand_over(_NODE.raw))}


# ----------------------------------------------------------------------------- identities


def identity_name(role: str, node_id: str) -> str:
    """A node's name on the bus: its certificate's CN and its zenoh user name."""
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    return f"{role}.{node_id}"


def node_identities(plan: Plan) -> list[tuple[str, str]]:
    """(role, node id) of every process of the run, as the orchestrator starts them."""
    out = [("world", f"world-{rid}") for rid in plan.rsus]
    out += [("links", "links"), ("cloud", "cloud")]
    out += [("rsu", rid) for rid in plan.rsus]
    out += [("cav", pid) for pid in plan.cav_processes]
    # the read-only bus tap (tap_node), started only when a run asks for a recording or a view: its
    # identity is issued for every run, so the plan need not say whether it runs
    out.append(("tap", "tap"))
    # a run over namespace hosts: each host's zenoh router (testbed.nodes.hosts), a bus identity of its own
    out += [("router", host) for host in plan.hosts]
    return out


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def issue(names: Iterable[str], secrets: RunSecrets | MemorySecrets, public_dir: Path, valid_s: float,
          admits: Mapping[str, Iterable[str]] | None = None, addresses: Iterable[str] = (),
          own_addresses: Mapping[str, Iterable[str]] | None = None) -> None:
    """A fresh CA, and for each name a certificate (``public_dir/<name>.pem``), a private key
    (``<name>.key``), a password (``<name>.pwd``) and zenoh's dictionary for its listeners
    (``users.<name>.txt``) in ``secrets``. ``admits``: per name, the names its listeners take (the
    others' passwords are not in its dictionary, so a node that is not meant to reach it cannot
    open a session there, and a node's dictionary gives away only those passwords); None: every
    name. ``addresses``: more IP addresses every certificate names (``--isolation netns``: the servers
    are reached at the run's namespace addresses, not at 127.0.0.1). ``own_addresses``: per name, addresses
    only its certificate names (a namespace host's router: the router address its nodes reach, its LAN
    and backbone addresses; no node's certificate names them, so no node can pose as a router there, the
    peers checking the name on connect). The CA's key lives only in this call."""
    names = list(names)
    for n in names:
        if ":" in n or not _NAME_RE.fullmatch(n):
            raise ValueError(f"bus identity {n!r}: letters, digits, '.', '-', '_' only")
    public_dir.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.UTC)
    start, end = now - _dt.timedelta(minutes=5), now + _dt.timedelta(seconds=valid_s)
    ca_key = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ldt run CA"),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, secrets.label)])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    (public_dir / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    addresses = list(addresses)
    own = {n: list(a) for n, a in (own_addresses or {}).items()}
    passwords: dict[str, str] = {}
    for n in names:
        san = x509.SubjectAlternativeName([
            x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
            *(x509.IPAddress(ipaddress.ip_address(a)) for a in dict.fromkeys([*addresses, *own.get(n, ())]))])
        key = _key()
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, n)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end).add_extension(san, critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                             content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        (public_dir / f"{n}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        secrets.write(f"{n}.key", _pem_key(key))
        passwords[n] = _secrets.token_urlsafe(24)
        secrets.write(f"{n}.pwd", passwords[n].encode("ascii"))
    for n in names:
        taken = names if admits is None else [m for m in names if m in set(admits.get(n, ()))]
        secrets.write(DICTIONARY_FILE.format(n), "".join(f"{m}:{passwords[m]}\n" for m in taken).encode("ascii"))
    del ca_key  # nothing more is issued for this run


@dataclass(frozen=True)
class Credentials:
    """What one node's zenoh sessions present and check: public certificates (paths and bytes) and,
    in memory, its private key, its password and its listeners' dictionary (``bus`` gives zenoh all
    of it inline; the secrets never appear in a repr)."""

    name: str
    ca: Path
    cert: Path
    ca_pem: bytes = field(repr=False)
    cert_pem: bytes = field(repr=False)
    key_pem: bytes = field(repr=False)
    password: str = field(repr=False)
    dictionary: bytes = field(repr=False)
    """zenoh's ``user:password`` lines of the names this node's listeners admit."""


def load_credentials(plan: Plan, role: str, node_id: str) -> Credentials:
    """The credentials of (role, node id) of the plan's closed bus: from what this process was handed
    (``take_node_secrets``), else from the plan's secrets folder; a missing one names itself."""
    if plan.bus.mode != "closed" or not plan.bus.certs:
        raise ValueError(f"{plan.source}: bus: mode {plan.bus.mode!r}: no credentials on an open bus")
    held = node_secrets()
    return credentials(held if held is not None else RunSecrets.of(plan), Path(plan.bus.certs),
                       identity_name(role, node_id))


def credentials(secrets: RunSecrets | MemorySecrets | NodeSecrets, certs: Path, name: str) -> Credentials:
    """The credentials ``issue`` made for ``name``: certificates from ``certs``, the rest from ``secrets``."""
    try:
        password = secrets.read(f"{name}.pwd").decode("ascii").strip()
    except FileNotFoundError:
        raise FileNotFoundError(f"no bus password for {name} (the run's secrets are gone?)") from None
    got: dict[str, bytes] = {}
    for what, read in (("ca", lambda: (certs / "ca.pem").read_bytes()),
                       ("cert", lambda: (certs / f"{name}.pem").read_bytes()),
                       ("key", lambda: secrets.read(f"{name}.key")),
                       ("dictionary", lambda: secrets.read(DICTIONARY_FILE.format(name)))):
        try:
            got[what] = read()
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"missing bus credential of {name}: {exc}") from None
    return Credentials(name=name, ca=certs / "ca.pem", cert=certs / f"{name}.pem", ca_pem=got["ca"],
                       cert_pem=got["cert"], key_pem=got["key"], password=password, dictionary=got["dictionary"])
