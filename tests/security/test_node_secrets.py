"""A process of the same user cannot read a node's secrets: no folder holds them, and the node's
``/proc`` and memory are closed to it.

Before, a run's private keys and passwords were files in a 0700 folder of the user (``RunSecrets``),
which any other process of that user could read (docs/security.md named it as not covered). Now
the orchestrator hands each node its own over an inherited socket, and the node makes itself
non-dumpable before it reads them (``pki.take_node_secrets``), so a process of the same uid that is
not root can neither open ``/proc/<pid>/{mem,environ,fd/*}`` nor ptrace it.

The stand-in node (``tests/security/node_standin.py``) runs the node's own code path
(``pki.take_node_secrets``, ``pki.credentials``, ``bus.peer`` with the identity: TLS and the
password inline, the dictionary a memfd) and listens; it and the attacker run as one unprivileged
uid (65534). The project's Python lives under root's 0700 home, so the stand-in starts as root,
imports what it needs, then drops to that uid and makes itself dumpable again, as any process that
uid starts is; only then does the code under test run. The attacker is the system's ``python3``
under ``setpriv``, with nothing of the project. ``[folder]`` is the old way, the secrets in a folder
of that uid beside a process of it: the attacker reads the key file, and that process's ``/proc``
too.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

UID = 65534
NAME = "rsu.rsu-1"
ROOT = Path(__file__).resolve().parents[2]
SYSTEM_PYTHON = "/usr/bin/python3"

ATTACK = r'''
import ctypes, json, os, sys
pid, places = int(sys.argv[1]), sys.argv[2:]
out = {"uid": os.getuid(), "key_files": [], "proc": {}, "fds": {}}
for place in places:
    for d, _, files in os.walk(place):
        for f in files:
            try:
                with open(os.path.join(d, f), "rb") as fh:
                    if b"PRIVATE KEY" in fh.read():
                        out["key_files"].append(os.path.join(d, f))
            except OSError:
                pass
for what in ("environ", "mem", "maps"):
    try:
        with open(f"/proc/{pid}/{what}", "rb") as fh:
            fh.read(1)
        out["proc"][what] = "read"
    except OSError as exc:
        out["proc"][what] = type(exc).__name__
try:
    fds = os.listdir(f"/proc/{pid}/fd")
    out["proc"]["fd"] = "listed"
except OSError as exc:
    fds, out["proc"]["fd"] = [], type(exc).__name__
for n in fds:
    try:
        with open(f"/proc/{pid}/fd/{n}", "rb") as fh:
            out["fds"][n] = fh.read(64).decode("latin-1")
    except OSError:
        pass
libc = ctypes.CDLL(None, use_errno=True)
PTRACE_SEIZE, PTRACE_DETACH = 0x4206, 17
ok = libc.ptrace(PTRACE_SEIZE, pid, 0, 0) == 0
out["ptrace"] = "attached" if ok else os.strerror(ctypes.get_errno())
if ok:
    libc.ptrace(PTRACE_DETACH, pid, 0, 0)
print(json.dumps(out))
'''


def _skip_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root (to run the node and the attacker as another uid)"
    if not shutil.which("setpriv") or not os.access(SYSTEM_PYTHON, os.X_OK):
        return f"needs setpriv and {SYSTEM_PYTHON}"
    return None


@pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or "")
@pytest.mark.parametrize("mode", ["socket", "folder"])
def test_a_process_of_the_same_uid_reads_no_secret_of_a_node(mode, monkeypatch):
    from testbed.nodes import bus, pki

    work = Path(tempfile.mkdtemp(prefix="ldt-node-secrets-"))
    shm_before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    proc = None
    try:
        os.chmod(work, 0o755)
        certs = work / "certs"
        mem = pki.MemorySecrets("attack-test")
        pki.issue([NAME, "cav.cav-1"], mem, certs, valid_s=600, admits={NAME: ["cav.cav-1"]})
        for p in [certs, *certs.iterdir()]:
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
        tls, udp = bus.endpoint("tls", bus.free_port()), bus.endpoint("udp", bus.free_port())
        # the old way's node: any process of that uid (nothing then kept it from reading its own files)
        argv = ([sys.executable, "-m", "tests.security.node_standin", str(certs), tls, udp] if mode == "socket" else
                ["setpriv", f"--reuid={UID}", f"--regid={UID}", "--clear-groups", SYSTEM_PYTHON, "-c",
                 "import os, sys; print('ready', os.getpid(), flush=True); sys.stdin.read()"])
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        pass_fds: tuple[int, ...] = ()
        places = [str(work), "/dev/shm"]
        if mode == "socket":
            fd = pki.hand_over(mem.bundle(pki.identity_secrets(NAME)))
            pass_fds, env[pki.SECRETS_FD_ENV] = (fd,), str(fd)
        else:  # the old secrets folder, the uid's own, as RunSecrets made it
            folder = work / f"ldt-secrets-{UID}" / "run"
            folder.mkdir(parents=True, mode=0o700)
            sec = pki.RunSecrets(folder)
            for n in pki.identity_secrets(NAME):
                sec.write(n, mem.read(n))
            for p in [folder.parent, folder, *folder.iterdir()]:
                os.chown(p, UID, UID)
        proc = subprocess.Popen(argv, cwd=ROOT, env=env, pass_fds=pass_fds, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        for fd in pass_fds:
            os.close(fd)
        line = proc.stdout.readline()
        assert line.startswith("ready "), line
        pid = int(line.split()[1])
        if mode == "socket":  # the node's sessions work with what it was given: a CAV of the run opens one
            bus.use_identity(bus.Identity(pki.credentials(mem, certs, "cav.cav-1")))
            try:
                bus.client_via(tls, timeout_ms=3000).close()
            finally:
                bus.use_identity(None)
        attack = subprocess.run(["setpriv", f"--reuid={UID}", f"--regid={UID}", "--clear-groups", SYSTEM_PYTHON,
                                 "-c", ATTACK, str(pid), *places], capture_output=True, text=True, timeout=30)
        got = json.loads(attack.stdout)
        assert got["uid"] == UID
        if mode == "socket":
            assert got["key_files"] == []
            assert got["proc"] == {"environ": "PermissionError", "mem": "PermissionError", "maps": "PermissionError",
                                   "fd": "PermissionError"}, got
            assert got["fds"] == {} and got["ptrace"] == "Operation not permitted"
        else:  # before: the key file was there to read, and the node's /proc was open to its uid
            assert got["key_files"] == [str(folder / f"{NAME}.key")]
            assert got["proc"]["environ"] == "read" and got["proc"]["fd"] == "listed"
    finally:
        if proc is not None:
            proc.stdin.close()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        shutil.rmtree(work, ignore_errors=True)
    # nothing was left in /dev/shm (zenoh's shared memory is off; the dictionary was a memfd)
    assert set(os.listdir("/dev/shm")) - shm_before == set() if os.path.isdir("/dev/shm") else True


