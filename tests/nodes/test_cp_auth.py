"""cp_auth's pieces one by one: the certificate chain, the signer, the replay window, the freshness
window's edges and the plausibility bounds (the attacks on a CAV are tests/security/test_cp_auth.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization

from testbed.nodes import cp_auth as A
from testbed.nodes import cp_message as cpm
from testbed.twin.frame import CATEGORY_CODE, PerceivedFrame

NOW = time.time()
S = 1_000_000_000


@pytest.fixture(scope="module")
def pki():
    root_key, root = A.make_root(NOW, 3600.0)
    keys = {r: A.new_key() for r in ("rsu-1", "rsu-2")}
    certs = {r: A.issue_rsu_cert(root_key, root, r, i + 1, k.public_key(), NOW, 3600.0)
             for i, (r, k) in enumerate(keys.items())}
    return root_key, root, keys, certs


def signed_bytes(signer: A.CpSigner, *, n: int = 3, seq: int = 1, rsu_id: int = 1, sent_ns: int | None = None,
                 t: float = 5.0, x: float = 1.0, speed: float = 5.0, length: float = 4.5, cat: str = "car",
                 origin=(9.0, 9.0)) -> bytes:
    z = np.zeros(n)
    pf = PerceivedFrame(t=t, frame=50, rsu_id="rsu-1", track_id=np.arange(n, dtype=np.int64),
                        category=np.full(n, CATEGORY_CODE[cat], np.int8), length=z + length, width=z + 0.6,
                        x=z + x, y=z, yaw=z, v=z + speed, v_lon=z + speed, v_lat=z)
    buf = cpm.encode(cpm.from_perceived(pf, rsu_id=rsu_id, seq=seq, origin_xy=origin), signed=True)
    cpm.stamp(buf, int(NOW * S) if sent_ns is None else sent_ns)
    signer.sign_into(buf)
    return bytes(buf)


def verifier(pki, **kw) -> A.CpVerifier:
    _, root, _, certs = pki
    chain = A.load_certs(root, list(certs.values()), NOW)
    cfg = dict(rsu="rsu-1", numeric_id=1, origin_xy=(9.0, 9.0), range_m=50.0) | kw
    return A.CpVerifier(A.VerifierConfig(**cfg), chain)


def reason(v: A.CpVerifier, data: bytes, recv_ns: int | None = None, run_t: float | None = None) -> str | None:
    try:
        v.check(data, int(NOW * S) if recv_ns is None else recv_ns, run_t)
    except A.CpRejected as exc:
        return exc.reason
    return None


# ---------------------------------------------------------------- certificates

def test_a_chain_to_the_root_binds_each_rsu_id_and_numeric_id(pki):
    _, root, _, certs = pki
    chain = A.load_certs(root, list(certs.values()), NOW)
    assert sorted((c.rsu, c.numeric_id) for c in chain.values()) == [("rsu-1", 1), ("rsu-2", 2)]
    assert {A.hashed_id8(c) for c in certs.values()} == set(chain)
    assert A.parse_rsu_uri(A.rsu_uri("rsu-7", 7)) == ("rsu-7", 7)
    for bad in ("ldt:rsu:x", "ldt:rsu::1", "ldt:cav:a:1", "ldt:rsu:a:99999", "ldt:rsu:a:b:1"):
        with pytest.raises(ValueError):
            A.parse_rsu_uri(bad)


def test_certificates_of_another_root_expired_or_twice_the_same_rsu_are_refused(pki):
    root_key, root, keys, certs = pki
    _, other_root = A.make_root(NOW, 3600.0)
    with pytest.raises(A.CertError, match="not issued by the CP root"):
        A.load_certs(other_root, [certs["rsu-1"]], NOW)
    # an attacker's own root that issues an "rsu-1" certificate: it chains to its root, not ours
    evil_key, evil_root = A.make_root(NOW, 3600.0)
    evil = A.issue_rsu_cert(evil_key, evil_root, "rsu-1", 1, keys["rsu-1"].public_key(), NOW, 3600.0)
    with pytest.raises(A.CertError, match="not issued by the CP root"):
        A.load_certs(root, [evil], NOW)
    with pytest.raises(A.CertError, match="not valid now"):  # the root expired first
        A.load_certs(root, [certs["rsu-1"]], NOW + 7200.0)
    short = A.issue_rsu_cert(root_key, root, "rsu-1", 1, keys["rsu-1"].public_key(), NOW - 7200.0, 3600.0)
    with pytest.raises(A.CertError, match="not now"):
        A.load_certs(root, [short], NOW)
    with pytest.raises(A.CertError, match="a second certificate for rsu-1"):
        A.load_certs(root, [certs["rsu-1"], certs["rsu-1"]], NOW)
    with pytest.raises(A.CertError, match="CP root: not a CA|not a self-signed CA"):
        A.load_certs(certs["rsu-1"], [certs["rsu-2"]], NOW)  # an RSU certificate is no root


def test_the_verifier_needs_the_certificate_of_its_own_rsu_with_the_plans_numeric_id(pki):
    _, root, _, certs = pki
    chain = A.load_certs(root, [certs["rsu-2"]], NOW)
    with pytest.raises(A.CertError, match="names rsu-1"):
        A.CpVerifier(A.VerifierConfig(rsu="rsu-1"), chain)
    with pytest.raises(A.CertError, match="numeric id 1, the plan says 5"):
        verifier(pki, numeric_id=5)


def test_the_signer_refuses_a_certificate_of_another_key_and_an_unsigned_buffer(pki):
    _, _, keys, certs = pki
    with pytest.raises(A.CertError, match="not for this key"):
        A.CpSigner(keys["rsu-1"], certs["rsu-2"])
    with pytest.raises(ValueError, match="signed=True"):
        A.CpSigner(keys["rsu-1"], certs["rsu-1"]).sign_into(cpm.encode(cpm.CpMessage(rsu_id=1, frame=0, seq=1, t=0)))


def test_staging_writes_public_certificates_apart_from_private_keys(tmp_path):
    from testbed.nodes.pki import RunSecrets

    secrets = RunSecrets(tmp_path / "secrets")
    (tmp_path / "secrets").mkdir(mode=0o700)  # the run's secrets folder (RunSecrets.create makes it)
    staged = A.stage_cp_pki({"rsu-1": 1}, tmp_path / "run" / "keys" / "cp", secrets.write, NOW, 3600.0)
    assert staged.root_cert.parent == staged.certs["rsu-1"].parent == tmp_path / "run" / "keys" / "cp"
    assert staged.keys["rsu-1"].parent == tmp_path / "secrets"
    assert staged.keys["rsu-1"].stat().st_mode & 0o777 == 0o600
    assert not any(b"PRIVATE" in p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file())
    signer = A.load_signer(staged.keys["rsu-1"], staged.certs["rsu-1"])
    chain = A.load_certs(staged.root_cert, [staged.certs["rsu-1"]], NOW)
    v = A.CpVerifier(A.VerifierConfig(rsu="rsu-1", numeric_id=1), chain)
    assert v.check(signed_bytes(signer), int(NOW * S)).seq == 1
    pem = staged.keys["rsu-1"].read_bytes()
    assert serialization.load_pem_private_key(pem, None).public_key() is not None


# ---------------------------------------------------------------- the replay window (RFC 4303 3.4.3)

def test_the_replay_window_edges():
    w = A.ReplayWindow(8)
    assert w.check(5) is None
    w.update(5)
    assert "accepted before" in w.check(5)
    assert w.check(4) is None and w.check(6) is None  # below top but unseen, and above
    w.update(20)  # a jump past the window: the old bits are gone
    assert w.check(13) is None  # 20 - 8 + 1: the lowest number inside
    assert "below the replay window" in w.check(12)
    w.update(13)
    assert "accepted before" in w.check(13)
    w.update(21)
    assert "below the replay window" in w.check(13)  # slid out
    for s in (14, 15, 19):
        assert w.check(s) is None
    assert w.check(20) is not None and w.check(21) is not None
    with pytest.raises(ValueError):
        A.ReplayWindow(0)


def test_the_window_is_updated_only_by_a_message_that_passed_every_check(pki):
    """A refused message (here: a bad signature) with a new number must not take that number."""
    _, _, keys, certs = pki
    v = verifier(pki)
    signer = A.CpSigner(keys["rsu-1"], certs["rsu-1"])
    good = signed_bytes(signer, seq=7)
    bad = bytearray(good)
    bad[-1] ^= 1
    assert reason(v, bytes(bad)) == "signature"
    assert reason(v, good) is None
    assert reason(v, good) == "replay"


# ---------------------------------------------------------------- freshness and plausibility

def test_the_freshness_window_edges_with_the_stated_skew(pki):
    _, _, keys, certs = pki
    signer = A.CpSigner(keys["rsu-1"], certs["rsu-1"])
    v = verifier(pki, accept_age_s=1.0, skew_s=0.01)
    sent = int(NOW * S)
    assert reason(v, signed_bytes(signer, seq=1, sent_ns=sent), sent + int(1.01 * S)) is None
    assert reason(v, signed_bytes(signer, seq=2, sent_ns=sent), sent + int(1.01 * S) + 1) == "stale"
    assert reason(v, signed_bytes(signer, seq=3, sent_ns=sent + int(0.01 * S)), sent) is None
    assert reason(v, signed_bytes(signer, seq=4, sent_ns=sent + int(0.01 * S) + 1), sent) == "future"


def test_plausibility_range_class_bounds_origin_and_t(pki):
    _, _, keys, certs = pki
    signer = A.CpSigner(keys["rsu-1"], certs["rsu-1"])
    v = verifier(pki, range_m=50.0, margin_m=10.0)
    seq = iter(range(1, 100))

    def r(**kw):
        return reason(v, signed_bytes(signer, seq=next(seq), **kw), run_t=5.0)  # generated at 5.0 s of the run

    assert r(x=59.9) is None and r(x=60.1) == "implausible"  # range + margin
    assert r(speed=69.0) is None and r(speed=71.0) == "implausible"  # car: 70 m/s
    assert r(cat="pedestrian", speed=9.0, length=0.3) is None
    assert r(cat="pedestrian", speed=12.0, length=0.3) == "implausible"
    assert r(cat="pedestrian", speed=1.0, length=4.5) == "implausible"  # a 4.5 m pedestrian
    assert r(cat="truck", length=18.0, speed=20.0) is None
    assert r(origin=(9.5, 9.0)) is None and r(origin=(19.0, 9.0)) == "implausible"
    assert r(t=5.0 + A.T_TOLERANCE_S + 0.02) == "implausible"  # perceived after it was generated
    assert r(t=1e9) == "implausible"
    assert r(t=5.0 - 1.0 - A.T_TOLERANCE_S + 0.01) is None
    assert reason(v, signed_bytes(signer, seq=next(seq), t=1e9)) is None  # before the first frame: t unknown


def test_one_encoding_per_signature_high_s_and_other_algorithms_are_refused(pki):
    """ECDSA's (r, n - s) verifies as well as (r, s): the signer writes the low-s form and the verifier
    takes no other, so a message has exactly one valid signature. An algorithm code other than
    ECDSA P-256's is refused before any key is used."""
    from cryptography.hazmat.primitives.asymmetric.utils import encode_dss_signature

    _, _, keys, certs = pki
    signer = A.CpSigner(keys["rsu-1"], certs["rsu-1"])
    good = signed_bytes(signer, seq=1)
    r, s = int.from_bytes(good[-64:-32], "big"), int.from_bytes(good[-32:], "big")
    assert s <= A._HALF_N
    high = good[:-32] + (A._N - s).to_bytes(32, "big")
    # the high-s twin is a valid ECDSA signature over the same bytes, by the library's own check
    certs["rsu-1"].public_key().verify(encode_dss_signature(r, A._N - s), high[:-64], A._ECDSA)
    v = verifier(pki)
    assert reason(v, high) == "signature"
    other_alg = bytearray(good)
    other_alg[-80 + 5] = 1
    assert reason(v, bytes(other_alg)) == "signature"
    assert reason(v, good) is None


# ---------------------------------------------------------------- the scenario's switch

def _scenario(**blocks) -> dict:
    return {"name": "cp-auth", "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
            "cavs": [{"id": "cav-1", "rsu": "rsu-1"}], **blocks}


def test_security_cp_is_signed_by_default_and_its_keys_are_validated_by_name():
    from testbed.errors import UserError
    from testbed.runs.scenario import parse_scenario

    scn = parse_scenario(_scenario(), source="s.yaml")
    assert scn.cp.auth == "signed" and scn.cp.accept_age_s == A.DEFAULT_ACCEPT_AGE_S
    assert scn.cp.skew_ms == A.DEFAULT_SKEW_S * 1e3 and scn.cp.replay_window == A.DEFAULT_REPLAY_WINDOW
    assert parse_scenario(_scenario(security={"cp": "plain"}), source="s.yaml").cp.auth == "plain"
    for blocks, where in (({"security": {"cp": "none"}}, "security.cp"),
                          ({"cp": {"accept_age_s": 0.1}}, "cp.accept_age_s"),
                          ({"cp": {"replay_window": 0}}, "cp.replay_window"),
                          ({"cp": {"skew_ms": -1}}, "cp.skew_ms"),
                          ({"cp": {"skew": 5}}, "skew")):
        with pytest.raises(UserError, match=where.replace(".", r"\.")):
            parse_scenario(_scenario(**blocks), source="s.yaml")


def test_the_cold_verify_bench_times_every_stage_of_a_message_that_verifies():
    """``python3 -m testbed.nodes.cp_auth --verify-cold`` (docs/nodes.md): each stage of a real check, both
    ways; a message that failed a check would raise here, so every figure is of an accepted message."""
    from testbed.nodes.cp_auth import bench_verify_cold

    got = bench_verify_cold(messages=3, idle_s=0.001, objects=2)
    stages = ("decode", "signature", "bounds", "ecdsa_verify")
    assert {f"{k}_{w}_us" for k in stages for w in ("warm", "after_idle")} <= set(got)
    assert all(got[f"{k}_{w}_us"] > 0 for k in stages for w in ("warm", "after_idle"))
