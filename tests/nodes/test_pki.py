"""The run's secrets folder and the bus credentials staging makes (testbed.nodes.pki)."""

from __future__ import annotations

import ipaddress
import os
import stat
import subprocess
import sys

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from testbed.nodes import pki


@pytest.fixture
def base(tmp_path, monkeypatch):
    b = tmp_path / "secrets-base"
    monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(b))
    return b


def test_the_secrets_folder_is_private_and_outside_and_gone_after(base, tmp_path):
    with pki.RunSecrets.create("my run") as sec:
        assert sec.dir.parent == pki.secrets_base()
        assert stat.S_IMODE(sec.dir.stat().st_mode) == 0o700
        assert stat.S_IMODE(sec.dir.parent.stat().st_mode) == 0o700
        p = sec.write("rsu.rsu-1.key", b"secret")
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
        with pytest.raises(FileExistsError):  # a secret is made once, never overwritten
            sec.write("rsu.rsu-1.key", b"other")
        for bad in ("../x", "a/b", ".hidden", "", pki.OWNER_FILE, "x" * 200):
            with pytest.raises(ValueError):
                sec.path(bad)
    assert not sec.dir.exists()
    sec.remove()  # twice is fine


def test_secrets_of_dead_runs_are_swept_and_live_ones_kept(base):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead_start = pki.proc_start(dead.pid)
    dead.wait()
    live = pki.RunSecrets.create("live")
    gone = pki.secrets_base() / "gone-run"
    gone.mkdir(mode=0o700)
    (gone / pki.OWNER_FILE).write_text(f"{dead.pid} {dead_start}\n")
    (gone / "cav.cav-1.key").write_bytes(b"k")
    young = pki.secrets_base() / "being-made"  # no owner yet: another run is making it
    young.mkdir(mode=0o700)
    swept = pki.sweep()
    assert swept == [gone] and not gone.exists()
    assert live.dir.is_dir() and young.is_dir()
    live.remove()


def test_the_base_folder_of_another_user_or_mode_is_not_trusted(base):
    base.parent.mkdir(parents=True, exist_ok=True)
    folder = base / f"ldt-secrets-{os.getuid()}"
    folder.mkdir(parents=True, mode=0o755)
    os.chmod(folder, 0o755)
    pki.secrets_base()
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700  # tightened, not used as it was


def test_issue_makes_a_ca_per_run_whose_key_is_nowhere(base, tmp_path):
    names = ["rsu.rsu-1", "cav.cav-1"]
    public = tmp_path / "run" / "keys" / "bus"
    with pki.RunSecrets.create("r") as sec:
        pki.issue(names, sec, public, valid_s=600)
        ca = x509.load_pem_x509_certificate((public / "ca.pem").read_bytes())
        for n in names:
            cert = x509.load_pem_x509_certificate((public / f"{n}.pem").read_bytes())
            cert.verify_directly_issued_by(ca)
            assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == n
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert ipaddress.ip_address("127.0.0.1") in san.get_values_for_type(x509.IPAddress)
            assert (cert.not_valid_after_utc - cert.not_valid_before_utc).total_seconds() <= 600 + 300 + 1
            key = serialization.load_pem_private_key(sec.path(f"{n}.key").read_bytes(), None)
            assert key.public_key() == cert.public_key()
            c = pki.credentials(sec, public, n)
            assert c.password and f"{n}:{c.password}\n" in c.dictionary.decode()
        # no private key in the public folder, and none of the secrets is the CA's
        assert not any(b"PRIVATE KEY" in p.read_bytes() for p in public.iterdir())
        keys = [serialization.load_pem_private_key(p.read_bytes(), None) for p in sec.dir.glob("*.key")]
        assert len(keys) == len(names)
        assert all(k.public_key() != ca.public_key() for k in keys)
        assert len({pki.credentials(sec, public, n).password for n in names}) == len(names)


def test_a_name_zenoh_cannot_carry_is_refused(base, tmp_path):
    with pki.RunSecrets.create("r") as sec:
        with pytest.raises(ValueError, match="rsu:rsu-1"):  # zenoh's dictionary is user:password
            pki.issue(["rsu:rsu-1"], sec, tmp_path / "pub", valid_s=60)
    with pytest.raises(ValueError):
        pki.identity_name("attacker", "x")
    assert pki.identity_name("cav", "cav-1") == "cav.cav-1"


def test_a_listener_s_dictionary_holds_only_the_names_it_admits(base, tmp_path):
    """A listener's dictionary is what zenoh checks an opener's password against: a name it does
    not admit cannot open a session there, and the file gives away no other password."""
    names = ["world.world-r", "rsu.r", "links.links"]
    admits = {"world.world-r": ["rsu.r", "links.links"], "rsu.r": []}
    with pki.RunSecrets.create("r") as sec:
        pki.issue(names, sec, tmp_path / "pub", valid_s=60, admits=admits)
        cred = {n: pki.credentials(sec, tmp_path / "pub", n) for n in names}
        assert cred["world.world-r"].dictionary.decode() == (
            f"rsu.r:{cred['rsu.r'].password}\nlinks.links:{cred['links.links'].password}\n")
        assert cred["rsu.r"].dictionary.decode() == "" and cred["links.links"].dictionary.decode() == ""


# ---- secrets in memory, handed to a node on a socket (no file system)


def _memory_run(tmp_path):
    mem = pki.MemorySecrets("r")
    pki.issue(["rsu.r", "cav.c"], mem, tmp_path / "pub", valid_s=60, admits={"rsu.r": ["cav.c"]})
    return mem


def test_memory_secrets_make_no_folder_and_a_node_gets_only_its_own(tmp_path, monkeypatch):
    monkeypatch.delenv(pki.SECRETS_BASE_ENV, raising=False)
    mem = _memory_run(tmp_path)
    assert mem.dir is None and not list(tmp_path.rglob("*.key")) and not list(tmp_path.rglob("*.pwd"))
    with pytest.raises(FileExistsError):
        mem.write("rsu.r.key", b"other")
    raw = mem.bundle(pki.identity_secrets("rsu.r"))
    got = pki.NodeSecrets(raw)
    assert got.names() == sorted(pki.identity_secrets("rsu.r"))  # nothing of cav.c's
    c = pki.credentials(got, tmp_path / "pub", "rsu.r")
    assert c.password == mem.read("rsu.r.pwd").decode() and b"PRIVATE KEY" in c.key_pem
    assert c.password not in repr(c) and "PRIVATE" not in repr(c)  # a log line never carries a secret
    with pytest.raises(FileNotFoundError):
        pki.credentials(got, tmp_path / "pub", "cav.c")
    for bad in (raw[:-1], b"x" + raw[1:], raw + b"}"):
        with pytest.raises(ValueError):
            pki.NodeSecrets(bad)
    mem.remove()
    with pytest.raises(FileNotFoundError):
        mem.read("rsu.r.key")


_CHILD = """
import json, os, sys
from testbed.nodes import pki
held = pki.take_node_secrets()
if sys.argv[1] == "exec":  # replace itself, as the RSU does after a freeze, handing its secrets on
    env = dict(os.environ, **pki.handover_env())
    os.execve(sys.executable, [sys.executable, "-c", sys.argv[2], "done", sys.argv[2]], env)
dumpable = __import__("ctypes").CDLL(None).prctl(3, 0, 0, 0, 0)  # PR_GET_DUMPABLE
print(json.dumps({"names": held.names(), "fd_env": os.environ.get(pki.SECRETS_FD_ENV), "dumpable": dumpable}))
"""


def test_a_node_reads_its_secrets_from_the_socket_sealed_and_hands_them_to_its_next_life(tmp_path):
    """The orchestrator's side (``hand_over``) and the node's (``take_node_secrets``) in a child
    process that re-executes itself (``handover_env``): after the exec it still has its secrets,
    from a socket again, and it is non-dumpable; the variable is gone from its environment."""
    mem = _memory_run(tmp_path)
    fd = pki.hand_over(mem.bundle(pki.identity_secrets("rsu.r")))
    try:
        out = subprocess.run([sys.executable, "-c", _CHILD, "exec", _CHILD], pass_fds=(fd,), capture_output=True,
                             text=True, timeout=60, env=dict(os.environ, **{pki.SECRETS_FD_ENV: str(fd)}))
    finally:
        os.close(fd)
    assert out.returncode == 0, out.stderr
    import json

    got = json.loads(out.stdout)
    assert got == {"names": sorted(pki.identity_secrets("rsu.r")), "fd_env": None, "dumpable": 0}
