"""CP authenticated per message, the idea of IEEE 1609.2 / ETSI TS 103 097, with ``cryptography``.

Who holds what:

* **the operator's CP root**: an ECDSA P-256 X.509 CA (:func:`make_root`), made in memory at staging
  for each run; only its certificate is written (``RUN/keys/cp/root.crt``); its private key is
  never written anywhere.
* **each RSU**: an ECDSA P-256 key of its own and a certificate the root issued for it
  (:func:`issue_rsu_cert`) that binds the RSU's id and numeric id to that key: subject CN and a
  SAN URI ``ldt:rsu:<id>:<numeric_id>`` (:func:`rsu_uri`), short validity (the run's length plus
  an hour), key usage digitalSignature only. Certificates are public (``RUN/keys/cp/<rsu>.crt``);
  the private key goes to the run's secrets folder, outside the run folder.
* **each CAV**: the root certificate and the RSU certificates (the plan names them). It checks
  every RSU certificate against the root once (:func:`load_certs`: signature, validity,
  the SAN) and then every CP message (:class:`CpVerifier`).

The RSU signs each message (:class:`CpSigner`) right after the send stamp is patched in: an
ECDSA signature over NIST P-256 with SHA-256 (IEEE 1609.2's and ETSI TS 103 097's
ecdsaNistP256; on this host it signs in ~2/3 and verifies in ~1/2 of Ed25519's time,
docs/kpi.md) over every byte before the signature, in the trailer that
``cp_message`` lays out (magic, version, algorithm, the signer's ``HashedId8``: the first 8 bytes
of sha256 of its certificate's DER, then the 64-byte signature).

The CAV accepts a message only if each check passes, in this order; the first that fails is the
``cp_rejects`` reason (:data:`REJECT_REASONS`):

1. ``oversize`` .. ``flags``: the decoder's own reasons (:data:`testbed.nodes.cp_message.DECODE_REASONS`):
   the decoder is the hardened parser of any bytes (it raises only its own error), so it runs
   first, and a malformed datagram is named for what is wrong with it;
2. ``unsigned``: no ``FLAG_SIGNED``, or no room for the trailer (signed mode only);
3. ``signature``: a trailer that is not this format (magic, version, algorithm), or a signature
   that does not verify over the exact bytes (one flipped bit anywhere);
4. ``unknown_signer``: the signer digest is none of the certificates that chain to the root;
5. ``expired``: the signer's certificate is not valid at the receipt time;
6. ``wrong_rsu``: signed by another RSU's certificate than the one the CAV is associated with
   (its ``rsu`` in the plan), or a header ``rsu_id`` that is not that certificate's numeric id;
7. ``stale``: generated (the header's ``send_time_ns``, the RSU's clock) more than
   ``accept_age_s + skew_s`` before the receipt (the CAV's clock);
   ``future``: generated more than ``skew_s`` after it;
8. ``implausible``: the header's origin is not the RSU's position (within ``ORIGIN_TOLERANCE_M``),
   ``t`` is not consistent with the generation time on the CAV's run clock, or an object lies
   outside the RSU's sensor range + ``margin_m``, or is faster or larger than its class allows
   (:data:`CLASS_BOUNDS`, tighter than the decoder's ``FLOAT_BOUNDS``);
9. ``replay``: its sequence number was accepted before, or lies below the replay window
   (:class:`ReplayWindow`, RFC 4303 section 3.4.3's sliding bitmap, one per RSU). The window is
   updated only by a message that passed every other check, so a forgery cannot move it.

Why the acceptance age (``accept_age_s``, 1 s) is not ``cp.max_age_s`` (0.15 s): a genuine
message that a slow link delivers at 0.4 s is late, not hostile; refusing it would cut the CP
latency distribution at 0.15 s and hide the link's tail from the KPI. Driving still uses CP only
while the newest accepted message is younger than ``max_age_s`` by its generation time
(``cav_logic``); a replay older than the window is refused by the replay window whatever its
age, and one of a message the CAV never received is refused once it is older than 1 s.

**Every encoding alike** (``cp.encoding``, ``cp_message.ENCODINGS``): a ros2 or cpm message is a
plain ROS 2 / ETSI payload and rmw_zenoh's attachment (seq, send stamp, GID); signed, the same
trailer follows the attachment's 33 bytes, its signature over ``payload || attachment[:33]``
(:meth:`CpSigner.sign_attachment`). The decoder step is ``cp_message.decode_foreign`` (its reasons:
the codec's and ``attachment``; then the compact format's value checks), and steps 2 to 9 are the
same. A ROS 2 message names neither its RSU nor an origin: the CAV's RSU and its position stand in,
so ``wrong_rsu`` and the origin check rest on the signature there (plain mode cannot tell).

``plain`` mode (``security.cp: plain``, for the side-by-side measurement) skips steps 2 to 6's
signature and certificate checks; the freshness, plausibility and replay checks stay on.

Pure: no zenoh, no clock of its own (the receipt stamp is passed in), no file but the ones the
staging helpers are told to write.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from testbed.errors import UserError
from testbed.nodes import cp_message as cpm
from testbed.runs.plan import Plan
from testbed.twin.frame import CATEGORIES

__all__ = [
    "AUTH_REASONS", "REJECT_REASONS", "MODES", "CLASS_BOUNDS", "DEFAULT_ACCEPT_AGE_S", "DEFAULT_SKEW_S",
    "DEFAULT_REPLAY_WINDOW", "DEFAULT_MARGIN_M", "ORIGIN_TOLERANCE_M", "T_TOLERANCE_S", "CERT_HOURS",
    "CpRejected", "CertError", "RsuCert", "CpSigner", "ReplayWindow", "VerifierConfig", "CpVerifier",
    "make_root", "issue_rsu_cert", "rsu_uri", "parse_rsu_uri", "hashed_id8", "load_certs", "stage_cp_pki",
    "StagedPki", "load_signer", "key_name", "new_key", "stage_plan", "signer_for", "verifier_for", "CERTS_DIR",
]

#: the reasons this module adds to the decoder's
AUTH_REASONS = ("unsigned", "signature", "unknown_signer", "expired", "wrong_rsu", "stale", "future",
                "implausible", "replay")
#: every ``cp_rejects.reason`` a CAV writes
REJECT_REASONS = cpm.WIRE_REASONS + AUTH_REASONS
#: ``security.cp``
MODES = ("signed", "plain")

DEFAULT_ACCEPT_AGE_S = 1.0  # 10 CP periods: later than this a message is refused as stale (module doc)
#: the clock skew allowed between an RSU and a CAV: here one host's clock (0 in fact); across hosts
#: PTP keeps clocks within a microsecond, NTP within a few ms: 10 ms covers NTP on a LAN
DEFAULT_SKEW_S = 0.010
DEFAULT_REPLAY_WINDOW = 64  # sequence numbers (RFC 4303's recommended minimum is 32; 64 = 6.4 s at 10 Hz)
DEFAULT_MARGIN_M = 10.0  # beyond the sensor range: a track the RSU coasts for a few frames after it left
ORIGIN_TOLERANCE_M = 1.0  # the header's origin against the RSU's position in the plan
#: ``t`` against the generation time on the CAV's run clock: the frame may be a little older than its
#: stamp (perception, encoding, the world's step) and the CAV's mapping of wall to run time is its last step's
T_TOLERANCE_S = 0.25
CERT_HOURS = 1.0  # an RSU certificate is valid for the run's length plus this

#: per twin category (``CATEGORIES``): max speed (m/s), max length (m), max width (m). The twin's
#: SUMO types (testbed/twin/traffic.py) are well inside: car 50 m/s, 4.5 x 1.8 m; truck 25 m/s,
#: 7.5 x 2.3 m; bus 10.5 x 2.5 m; motorcycle 2.2 x 0.8; bicycle 1.8 x 0.65; pedestrian 3 m/s,
#: 0.3 x 0.5 m; false positives ("unknown") at most 2.5 x 2.0 m and still.
CLASS_BOUNDS: dict[str, tuple[float, float, float]] = {
    "car": (70.0, 7.0, 3.0),
    "truck": (50.0, 25.0, 3.5),
    "bus": (50.0, 25.0, 3.5),
    "motorcycle": (70.0, 3.5, 1.5),
    "bicycle": (25.0, 3.0, 1.5),
    "pedestrian": (10.0, 1.5, 1.5),
    "unknown": (70.0, 25.0, 5.0),
}
_BOUNDS = np.array([CLASS_BOUNDS[c] for c in CATEGORIES], dtype=np.float64)
_URI_PREFIX = "ldt:rsu:"
_ECDSA = ec.ECDSA(hashes.SHA256())
#: the order of P-256's group (FIPS 186-4 D.1.2.3), and its half: signatures are kept low-s
_N = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551
_HALF_N = _N // 2


class CpRejected(UserError):
    """A CP message the CAV does not accept; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        assert reason in REJECT_REASONS, reason
        self.reason = reason
        super().__init__(f"CP message rejected ({reason}): {message}")


class CertError(UserError):
    """An RSU certificate that does not chain to the root, is not valid now, or binds no RSU id."""


# ----------------------------------------------------------------------------- certificates

def rsu_uri(rsu_id: str, numeric_id: int) -> str:
    """The SAN URI that binds an RSU's id and numeric id to its key: ``ldt:rsu:<id>:<numeric_id>``."""
    if ":" in rsu_id or not rsu_id:
        raise ValueError(f"RSU id {rsu_id!r}: must be non-empty and without ':'")
    return f"{_URI_PREFIX}{rsu_id}:{int(numeric_id)}"


def parse_rsu_uri(uri: str) -> tuple[str, int]:
    """``(rsu_id, numeric_id)`` of :func:`rsu_uri`'s form; ValueError otherwise."""
    if not uri.startswith(_URI_PREFIX):
        raise ValueError(f"{uri!r} is not an {_URI_PREFIX}<id>:<numeric> URI")
    rest = uri[len(_URI_PREFIX):]
    rid, sep, num = rest.rpartition(":")
    if not sep or not rid or ":" in rid or not num.isdigit() or int(num) >= 1 << 16:
        raise ValueError(f"{uri!r} is not an {_URI_PREFIX}<id>:<numeric> URI")
    return rid, int(num)


def hashed_id8(cert: x509.Certificate) -> bytes:
    """The first 8 bytes of sha256 over the certificate's DER: its name in a trailer (1609.2's HashedId8)."""
    return hashlib.sha256(cert.public_bytes(serialization.Encoding.DER)).digest()[:8]


def _utc(t_s: float) -> _dt.datetime:
    return _dt.datetime.fromtimestamp(t_s, _dt.UTC)


def new_key() -> ec.EllipticCurvePrivateKey:
    """A fresh ECDSA P-256 key (the RSUs' and the root's)."""
    return ec.generate_private_key(ec.SECP256R1())


def make_root(now_s: float, valid_s: float, *, name: str = "ldt operator CP root") -> tuple[
        ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A fresh ECDSA P-256 CA: key and self-signed certificate, valid from a minute before ``now_s`` for
    ``valid_s``."""
    key = new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(_utc(now_s - 60.0)).not_valid_after(_utc(now_s + valid_s))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def issue_rsu_cert(root_key: ec.EllipticCurvePrivateKey, root_cert: x509.Certificate, rsu_id: str, numeric_id: int,
                   public_key: ec.EllipticCurvePublicKey, now_s: float, valid_s: float) -> x509.Certificate:
    """The root's certificate for one RSU's key: CN and SAN URI :func:`rsu_uri`, signing only, not a CA."""
    uri = rsu_uri(rsu_id, numeric_id)
    return (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, uri)]))
            .issuer_name(root_cert.subject).public_key(public_key).serial_number(x509.random_serial_number())
            .not_valid_before(_utc(now_s - 60.0)).not_valid_after(_utc(now_s + valid_s))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CODE_SIGNING]), critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.UniformResourceIdentifier(uri)]), critical=False)
            .sign(root_key, hashes.SHA256()))


@dataclass(frozen=True)
class RsuCert:
    """One RSU certificate that chains to the root: whom it names, its key, when it is valid."""

    rsu: str
    numeric_id: int
    public_key: ec.EllipticCurvePublicKey
    digest: bytes
    """:func:`hashed_id8` of the certificate."""
    not_before_ns: int
    not_after_ns: int


def _check_rsu_cert(cert: x509.Certificate, root: x509.Certificate, now_s: float, where: str) -> RsuCert:
    try:
        cert.verify_directly_issued_by(root)
    except (ValueError, TypeError, InvalidSignature) as exc:
        raise CertError(f"{where}: not issued by the CP root {root.subject.rfc4514_string()} "
                        f"({type(exc).__name__}: {exc})") from None
    nb, na = cert.not_valid_before_utc.timestamp(), cert.not_valid_after_utc.timestamp()
    if not nb <= now_s <= na:
        raise CertError(f"{where}: valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M:%S} to "
                        f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M:%S} UTC, not now ({_utc(now_s):%Y-%m-%d %H:%M:%S})")
    try:
        bc = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound as exc:
        raise CertError(f"{where}: {exc}") from None
    if bc.ca:
        raise CertError(f"{where}: a CA certificate cannot sign CP")
    uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    if len(uris) != 1:
        raise CertError(f"{where}: expected one SAN URI {_URI_PREFIX}<id>:<numeric>, got {uris!r}")
    try:
        rid, num = parse_rsu_uri(uris[0])
    except ValueError as exc:
        raise CertError(f"{where}: {exc}") from None
    key = cert.public_key()
    if not isinstance(key, ec.EllipticCurvePublicKey) or not isinstance(key.curve, ec.SECP256R1):
        raise CertError(f"{where}: the key is {type(key).__name__}, CP signatures are ECDSA P-256")
    return RsuCert(rid, num, key, hashed_id8(cert), int(nb * 1e9), int(na * 1e9))


def _read_cert(path: str | Path, what: str) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError) as exc:
        raise CertError(f"{what} {path}: cannot be read as a PEM certificate ({exc})") from None


def load_certs(root: x509.Certificate | str | Path, certs: Sequence[x509.Certificate | str | Path],
               now_s: float) -> dict[bytes, RsuCert]:
    """The RSU certificates that chain to ``root``, by :func:`hashed_id8`; a CertError for any that
    does not, is not valid at ``now_s``, or names an RSU twice. The root must be a valid self-signed CA."""
    root_c = root if isinstance(root, x509.Certificate) else _read_cert(root, "CP root")
    try:
        root_c.verify_directly_issued_by(root_c)
        bc = root_c.extensions.get_extension_for_class(x509.BasicConstraints).value
    except (ValueError, TypeError, InvalidSignature, x509.ExtensionNotFound) as exc:
        raise CertError(f"CP root: not a self-signed CA ({type(exc).__name__}: {exc})") from None
    if not bc.ca:
        raise CertError("CP root: not a CA certificate")
    if not root_c.not_valid_before_utc.timestamp() <= now_s <= root_c.not_valid_after_utc.timestamp():
        raise CertError("CP root: not valid now")
    out: dict[bytes, RsuCert] = {}
    named: set[str] = set()
    for i, c in enumerate(certs):
        where = f"RSU certificate {c}" if not isinstance(c, x509.Certificate) else f"RSU certificate [{i}]"
        cert = c if isinstance(c, x509.Certificate) else _read_cert(c, "RSU certificate")
        rc = _check_rsu_cert(cert, root_c, now_s, where)
        if rc.rsu in named:
            raise CertError(f"{where}: a second certificate for {rc.rsu}")
        named.add(rc.rsu)
        out[rc.digest] = rc
    return out


# ----------------------------------------------------------------------------- signing

class CpSigner:
    """The RSU's signer: fills the trailer of a ``FLAG_SIGNED`` message (``cp_message.encode(signed=True)``)."""

    def __init__(self, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        fmt = (serialization.Encoding.X962, serialization.PublicFormat.UncompressedPoint)
        if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(key.curve, ec.SECP256R1) \
                or not isinstance(cert.public_key(), ec.EllipticCurvePublicKey) \
                or cert.public_key().public_bytes(*fmt) != key.public_key().public_bytes(*fmt):
            raise CertError("CP signer: the certificate is not for this key")
        self.key = key
        self.cert = cert
        self.digest = hashed_id8(cert)
        self._prefix = cpm.TRAILER.pack(cpm.TRAILER_MAGIC, cpm.TRAILER_VERSION, cpm.SIG_ECDSA_P256, 0, self.digest,
                                        bytes(cpm.SIGNATURE_BYTES))[:cpm.TRAILER_SIGNED_PREFIX]

    def warm(self) -> None:
        """Sign a throwaway: after 100 ms idle (a 10 Hz RSU) a P-256 signature costs ~200 us on this host,
        right after another ~40 (OpenSSL's tables are back in the cache; docs/kpi.md). The RSU calls this
        before it stamps a message, so the signature inside the measured latency is the warm one."""
        self.key.sign(b"warm", _ECDSA)

    def sign_into(self, buf: bytearray) -> None:
        """Write the trailer into the last 80 bytes of ``buf`` and sign everything before the signature.
        Call it after ``cp_message.stamp``: the signature covers the stamp."""
        n = len(buf)
        if n < cpm.HEADER_BYTES + cpm.TRAILER_BYTES or not buf[cpm.FLAGS_OFFSET] & cpm.FLAG_SIGNED:
            raise ValueError("sign_into: not a message encoded with signed=True")
        start = n - cpm.TRAILER_BYTES
        buf[start:start + cpm.TRAILER_SIGNED_PREFIX] = self._prefix
        end = n - cpm.SIGNATURE_BYTES
        r, s = decode_dss_signature(self.key.sign(bytes(memoryview(buf)[:end]), _ECDSA))
        if s > _HALF_N:  # the low-s form: (r, n - s) verifies too, and a message has one signature
            s = _N - s
        buf[end:] = r.to_bytes(32, "big") + s.to_bytes(32, "big")

    def sign_attachment(self, payload: bytes, att: bytearray) -> None:
        """Sign a ros2 or cpm message (``cp_message.encode_foreign(signed=True)``): the trailer goes in
        the attachment after its 33 rmw_zenoh bytes, the signature over ``payload || attachment[:33]``
        (so the stamp and sequence number are covered and the payload stays a plain message).
        Call it after ``cp_message.stamp_attachment``."""
        if len(att) != cpm.SIGNED_ATTACHMENT_BYTES:
            raise ValueError("sign_attachment: not an attachment encoded with signed=True")
        head = cpm.ATTACHMENT_BYTES
        att[head:head + cpm.TRAILER_SIGNED_PREFIX] = self._prefix
        r, s = decode_dss_signature(self.key.sign(bytes(payload) + bytes(att[:head]), _ECDSA))
        if s > _HALF_N:
            s = _N - s
        att[head + cpm.TRAILER_SIGNED_PREFIX:] = r.to_bytes(32, "big") + s.to_bytes(32, "big")


def load_signer(key_path: str | Path, cert_path: str | Path) -> CpSigner:
    """The RSU's signer from its private key (PEM, PKCS#8) and its certificate (PEM)."""
    try:
        pem = Path(key_path).read_bytes()
    except OSError as exc:
        raise CertError(f"CP signing key {key_path}: cannot be read ({exc})") from None
    return signer_from_pem(pem, cert_path, str(key_path))


def signer_from_pem(key_pem: bytes, cert_path: str | Path, where: str = "in memory") -> CpSigner:
    """The RSU's signer from its private key's PEM bytes (as a node holds it: ``pki.NodeSecrets``)."""
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError) as exc:
        raise CertError(f"CP signing key {where}: cannot be read ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(key.curve, ec.SECP256R1):
        raise CertError(f"CP signing key {where}: not an ECDSA P-256 key")
    return CpSigner(key, _read_cert(cert_path, "RSU certificate"))


# ----------------------------------------------------------------------------- the replay window

class ReplayWindow:
    """RFC 4303 section 3.4.3's anti-replay window over sequence numbers, as a sliding bitmap.

    ``top`` is the highest number accepted; bit ``i`` of the bitmap says ``top - i`` was accepted.
    A number above ``top`` is new; one at or below ``top - size`` is too old (refused, as RFC 4303
    does: it cannot be told from a replay); one inside is new if its bit is clear. :meth:`check`
    only looks; :meth:`update` records an accepted number (after the message passed every other
    check, so that a forgery never moves the window)."""

    def __init__(self, size: int = DEFAULT_REPLAY_WINDOW) -> None:
        if not 1 <= int(size) <= 4096:
            raise ValueError(f"replay window size {size}: 1 to 4096")
        self.size = int(size)
        self.top = -1  # nothing accepted yet
        self.bits = 0

    def check(self, seq: int) -> str | None:
        """None if ``seq`` is new, else why not (a line)."""
        if self.top < 0 or seq > self.top:
            return None
        if seq <= self.top - self.size:
            return f"seq {seq} is below the replay window ({self.top - self.size + 1}..{self.top})"
        if self.bits >> (self.top - seq) & 1:
            return f"seq {seq} was accepted before"
        return None

    def update(self, seq: int) -> None:
        if self.top < 0:
            self.top, self.bits = seq, 1
        elif seq > self.top:
            shift = seq - self.top
            self.bits = ((self.bits << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self.top = seq
        else:
            self.bits |= 1 << (self.top - seq)


# ----------------------------------------------------------------------------- the verifier

@dataclass(frozen=True)
class VerifierConfig:
    """What one CAV's CP checks depend on (from the plan)."""

    rsu: str
    """The RSU the CAV is associated with (its ``rsu`` in the plan)."""
    numeric_id: int | None = None
    """That RSU's numeric id (the header's ``rsu_id``); None: not checked (plain mode without a plan)."""
    signed: bool = True
    """``security.cp: signed``: only messages signed by the RSU's certificate are accepted."""
    origin_xy: tuple[float, float] | None = None
    """The RSU's map position; None: the header's origin is not checked."""
    range_m: float | None = None
    """The RSU's sensor range (its twin profile's ``rsu.sensor_range_m``); None: positions not checked."""
    accept_age_s: float = DEFAULT_ACCEPT_AGE_S
    skew_s: float = DEFAULT_SKEW_S
    replay_window: int = DEFAULT_REPLAY_WINDOW
    margin_m: float = DEFAULT_MARGIN_M
    max_bytes: int | None = None
    """The largest message accepted (checked first); None: the decoder's limits (16 MiB raw, else an
    object list of 1000 objects and the trailer; a ros2 or cpm payload: its codec's)."""
    encoding: str = "compact"
    """``cp.encoding`` (``cp_message.ENCODINGS``): ros2 and cpm messages come with an attachment
    (``cp_message.decode_foreign``) whose trailer holds the signature."""


@dataclass
class CpVerifier:
    """One CAV's CP checks (module docstring): :meth:`check` accepts a message or raises :class:`CpRejected`.

    ``certs``: the RSU certificates that chain to the root (:func:`load_certs`); required when signed."""

    cfg: VerifierConfig
    certs: Mapping[bytes, RsuCert] = field(default_factory=dict)
    windows: dict[str, ReplayWindow] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = self.cfg
        if c.accept_age_s <= 0 or c.skew_s < 0 or c.margin_m < 0:
            raise ValueError(f"verifier: accept_age_s {c.accept_age_s} > 0, skew_s {c.skew_s} >= 0, "
                             f"margin_m {c.margin_m} >= 0")
        self.own: RsuCert | None = None
        if c.signed:
            mine = [rc for rc in self.certs.values() if rc.rsu == c.rsu]
            if not mine:
                raise CertError(f"no certificate that chains to the CP root names {c.rsu}")
            self.own = mine[0]
            if c.numeric_id is not None and self.own.numeric_id != c.numeric_id:
                raise CertError(f"the certificate of {c.rsu} binds numeric id {self.own.numeric_id}, the plan "
                                f"says {c.numeric_id}")
        self._numeric = self.own.numeric_id if self.own is not None else c.numeric_id
        self._accept_ns = int(round((c.accept_age_s + c.skew_s) * 1e9))
        self._skew_ns = int(round(c.skew_s * 1e9))
        self._max_r2 = None if c.range_m is None else (c.range_m + c.margin_m) ** 2
        cpm.warm_codec(c.encoding)  # the first ros2/cpm decode builds its codec: not on the first message

    def check(self, data: bytes | bytearray | memoryview, recv_ns: int, run_t: float | None = None,
              attachment: bytes | bytearray | memoryview | None = None) -> cpm.CpMessage:
        """The decoded message if it passes every check at receipt ``recv_ns`` (the CAV's clock);
        ``run_t``: the CAV's run time at ``recv_ns`` (None before its first world frame: ``t`` is not
        checked); ``attachment``: the sample's (ros2 and cpm encodings). Raises :class:`CpRejected`
        with the first reason that fails."""
        mv = memoryview(data)
        c = self.cfg
        msg = self._decode(mv, attachment)
        if c.signed:
            if c.encoding == "compact":
                self._check_signature(mv, recv_ns)
            else:
                self._check_attachment_signature(mv, attachment, recv_ns)
        if self._numeric is not None and msg.rsu_id != self._numeric:
            raise CpRejected("wrong_rsu", f"header rsu_id {msg.rsu_id}, {c.rsu} is {self._numeric}")
        age = recv_ns - msg.send_time_ns
        if age > self._accept_ns:
            raise CpRejected("stale", f"generated {age / 1e9:.3f} s before its receipt (accepted: "
                                      f"{c.accept_age_s:g} s + {c.skew_s:g} s skew)")
        if age < -self._skew_ns:
            raise CpRejected("future", f"generated {-age / 1e9:.3f} s after its receipt (skew: {c.skew_s:g} s)")
        self._check_plausible(msg, recv_ns, run_t)
        w = self.windows.get(c.rsu)
        if w is None:
            w = self.windows[c.rsu] = ReplayWindow(c.replay_window)
        why = w.check(msg.seq)
        if why:
            raise CpRejected("replay", why)
        w.update(msg.seq)
        return msg

    def _decode(self, mv: memoryview, attachment: bytes | bytearray | memoryview | None) -> cpm.CpMessage:
        """The message in this run's encoding, or the decoder's reason (the hardened parser of any
        bytes runs first: its reasons say what the bytes are)."""
        c = self.cfg
        if c.encoding != "compact":
            try:
                return cpm.decode_foreign(mv, attachment, c.encoding, rsu_id=self._numeric or 0,
                                          origin_xy=c.origin_xy or (0.0, 0.0), max_bytes=c.max_bytes)
            except cpm.CpDecodeError as exc:
                raise CpRejected(exc.reason, str(exc)) from None
        limit = cpm.MAX_RAW_MESSAGE_BYTES if c.max_bytes is None else c.max_bytes
        if mv.nbytes > limit:
            raise CpRejected("oversize", f"{mv.nbytes} bytes is more than the {limit} allowed")
        try:
            return cpm.decode(mv, max_bytes=c.max_bytes)
        except cpm.CpDecodeError as exc:
            raise CpRejected(exc.reason, str(exc)) from None

    def _check_attachment_signature(self, payload: memoryview, attachment: bytes | bytearray | memoryview | None,
                                    recv_ns: int) -> None:
        att = bytes(attachment) if attachment is not None else b""
        if len(att) != cpm.SIGNED_ATTACHMENT_BYTES:
            raise CpRejected("unsigned", f"an attachment of {len(att)} bytes has no signature trailer; this run "
                                         "accepts signed CP only")
        self._check_trailer(att[cpm.ATTACHMENT_BYTES:], bytes(payload) + att[:cpm.ATTACHMENT_BYTES], recv_ns)

    def _check_signature(self, mv: memoryview, recv_ns: int) -> None:
        n = len(mv)
        if n < cpm.HEADER_BYTES + cpm.TRAILER_BYTES or n < cpm.FLAGS_OFFSET + 1 \
                or not mv[cpm.FLAGS_OFFSET] & cpm.FLAG_SIGNED:
            raise CpRejected("unsigned", "no signature trailer (FLAG_SIGNED); this run accepts signed CP only")
        self._check_trailer(mv[n - cpm.TRAILER_BYTES:], mv[:n - cpm.SIGNATURE_BYTES], recv_ns)

    def _check_trailer(self, trailer: bytes | memoryview, covered: bytes | memoryview, recv_ns: int) -> None:
        """The trailer's format, signer and signature over ``covered`` (what the RSU signed)."""
        magic, version, alg, reserved, signer, sig = cpm.TRAILER.unpack_from(trailer, 0)
        if magic != cpm.TRAILER_MAGIC or version != cpm.TRAILER_VERSION or alg != cpm.SIG_ECDSA_P256 or reserved:
            raise CpRejected("signature", f"trailer magic {magic!r}, version {version}, algorithm {alg}, "
                                          f"reserved {reserved}: not an ECDSA P-256 trailer of version 1")
        rc = self.certs.get(signer)
        if rc is None:
            raise CpRejected("unknown_signer", f"signer {signer.hex()} is no certificate of the CP root")
        if rc is not self.own:
            raise CpRejected("wrong_rsu", f"signed by {rc.rsu}'s certificate; this CAV takes CP from {self.cfg.rsu}")
        if not rc.not_before_ns <= recv_ns <= rc.not_after_ns:
            raise CpRejected("expired", f"{rc.rsu}'s certificate is not valid at the receipt")
        r, s = int.from_bytes(sig[:32], "big"), int.from_bytes(sig[32:], "big")
        if not (0 < r < _N and 0 < s <= _HALF_N):
            raise CpRejected("signature", "r or s out of range, or s not in its lower half")
        try:
            rc.public_key.verify(encode_dss_signature(r, s), covered, _ECDSA)
        except InvalidSignature:
            raise CpRejected("signature", f"the signature of {rc.rsu} does not verify over these bytes") from None

    def _check_plausible(self, msg: cpm.CpMessage, recv_ns: int, run_t: float | None) -> None:
        c = self.cfg
        if c.origin_xy is not None and math.hypot(msg.origin_x - c.origin_xy[0],
                                                  msg.origin_y - c.origin_xy[1]) > ORIGIN_TOLERANCE_M:
            raise CpRejected("implausible", f"header origin ({msg.origin_x:.1f}, {msg.origin_y:.1f}) is not "
                                            f"{c.rsu}'s position {c.origin_xy}")
        if run_t is not None:
            # the frame was perceived at most accept_age before its generation, never after it
            gen_t = run_t - (recv_ns - msg.send_time_ns) / 1e9
            if not gen_t - c.accept_age_s - T_TOLERANCE_S <= msg.t <= gen_t + c.skew_s + T_TOLERANCE_S:
                raise CpRejected("implausible", f"t = {msg.t:.6g} s, but it was generated at {gen_t:.3f} s of the "
                                                f"run")
        if not len(msg) or msg.points is not None:
            return
        x = msg.x.astype(np.float64)
        y = msg.y.astype(np.float64)
        if self._max_r2 is not None:
            r2 = x * x + y * y
            if r2.max() > self._max_r2:
                i = int(np.argmax(r2))
                raise CpRejected("implausible", f"object {i} at {math.sqrt(float(r2[i])):.1f} m from {c.rsu}, "
                                                f"outside its range {c.range_m:g} m + {c.margin_m:g} m")
        b = _BOUNDS[cpm.label_to_category(msg.label).astype(np.intp)]
        speed = np.hypot(msg.v_lon.astype(np.float64), msg.v_lat.astype(np.float64))
        bad = (speed > b[:, 0]) | (msg.length > b[:, 1]) | (msg.width > b[:, 2])
        if bad.any():
            i = int(np.argmax(bad))
            cat = CATEGORIES[int(cpm.label_to_category(msg.label[i]))]
            raise CpRejected("implausible", f"object {i} ({cat}): {float(speed[i]):.1f} m/s, {float(msg.length[i]):.1f}"
                                            f" x {float(msg.width[i]):.1f} m is past the {cat} bounds "
                                            f"{CLASS_BOUNDS[cat]}")

    def check_signed_only(self, data: bytes, recv_ns: int,
                          attachment: bytes | bytearray | memoryview | None = None) -> cpm.CpMessage | None:
        """The message if its signature and signer are good (the direct path's measurement rows: no
        freshness or replay state); None otherwise."""
        try:
            mv = memoryview(data)
            msg = self._decode(mv, attachment)
            if self.cfg.signed:
                if self.cfg.encoding == "compact":
                    self._check_signature(mv, recv_ns)
                else:
                    self._check_attachment_signature(mv, attachment, recv_ns)
        except (CpRejected, cpm.CpDecodeError):
            return None
        if self._numeric is not None and msg.rsu_id != self._numeric:
            return None
        return msg


# ----------------------------------------------------------------------------- staging, and the nodes' view

#: the folder of the run's CP certificates (public): ``RUN/keys/cp``
CERTS_DIR = ("keys", "cp")
ROOT_FILE = "root.crt"


def key_name(rsu_id: str) -> str:
    """The name of an RSU's CP signing key in the run's secrets folder (``pki.RunSecrets``)."""
    return f"cp-{rsu_id}.key"


@dataclass(frozen=True)
class StagedPki:
    """What :func:`stage_cp_pki` wrote: public certificates in the run folder, keys in the secrets folder."""

    root_cert: Path
    certs: dict[str, Path]
    keys: dict[str, Path]


def stage_cp_pki(rsus: Mapping[str, int], public_dir: str | Path, write_secret: Callable[[str, bytes], Path],
                 now_s: float, valid_s: float) -> StagedPki:
    """Make a CP root in memory, a key and certificate per RSU (``rsus``: id -> numeric id), valid for
    ``valid_s`` from ``now_s``. Certificates go to ``public_dir`` (``root.crt``, ``<rsu>.crt``); each RSU's
    private key (PEM, PKCS#8) is handed to ``write_secret(name, bytes)`` (``pki.RunSecrets.write``: the
    run's 0700 secrets folder, never the run folder). The root's private key is dropped when this returns:
    nothing can be issued later."""
    public_dir = Path(public_dir)
    public_dir.mkdir(parents=True, exist_ok=True)
    root_key, root = make_root(now_s, valid_s)
    pem = serialization.Encoding.PEM
    root_path = public_dir / ROOT_FILE
    root_path.write_bytes(root.public_bytes(pem))
    certs, keys = {}, {}
    for rid, num in rsus.items():
        key = new_key()
        cert = issue_rsu_cert(root_key, root, rid, num, key.public_key(), now_s, valid_s)
        certs[rid] = public_dir / f"{rid}.crt"
        certs[rid].write_bytes(cert.public_bytes(pem))
        keys[rid] = write_secret(key_name(rid), key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                                  serialization.NoEncryption()))
    return StagedPki(root_path, certs, keys)


def stage_plan(plan: Plan, secrets, now_s: float, valid_s: float) -> Plan:
    """Staging's step for CP (``security.cp: signed``): the root and each planned RSU's certificate to
    ``RUN/keys/cp``, their keys to ``secrets`` (a ``pki.RunSecrets``), and the plan naming the folder
    (``cp_certs``). Plain CP: the plan as it is, nothing written."""
    if plan.cp.auth != "signed":
        return plan
    public = Path(plan.run_dir).joinpath(*CERTS_DIR)
    stage_cp_pki({rid: r.numeric_id for rid, r in plan.rsus.items()}, public, secrets.write, now_s, valid_s)
    return dataclasses.replace(plan, cp_certs=str(public))


def _signed(plan: Plan) -> bool:
    if plan.cp.auth not in MODES:
        raise CertError(f"{plan.source}: cp.auth: {plan.cp.auth!r}, expected one of {', '.join(MODES)}")
    if plan.cp.auth == "signed" and not plan.cp_certs:
        raise CertError(f"{plan.source}: cp_certs: signed CP, but the plan names no certificate folder (staging makes "
                        "it: cp_auth.stage_plan; or security.cp: plain)")
    return plan.cp.auth == "signed"


def signer_for(plan: Plan, rsu_id: str) -> CpSigner | None:
    """The RSU's signer (its key from what the orchestrator handed this process, ``pki.NodeSecrets``,
    else from the run's secrets folder; its certificate from ``cp_certs``); None for plain CP."""
    if not _signed(plan):
        return None
    from testbed.nodes import pki

    cert = Path(plan.cp_certs) / f"{rsu_id}.crt"
    held = pki.node_secrets()
    if held is not None:
        try:
            return signer_from_pem(held.read(key_name(rsu_id)), cert, key_name(rsu_id))
        except FileNotFoundError as exc:
            raise CertError(f"CP signing key of {rsu_id}: {exc}") from None
    return load_signer(pki.RunSecrets.of(plan).path(key_name(rsu_id)), cert)


def verifier_for(plan: Plan, cav_id: str, now_s: float) -> CpVerifier:
    """The CAV's verifier from the plan: its RSU, that RSU's numeric id, map position and sensor range,
    the ``cp`` block's windows, and (signed CP) every RSU certificate checked against the root at
    ``now_s``."""
    from testbed.twin.traffic import load_twin_profile
    from testbed.twin.world import resolve_intersection

    cav = plan.cavs[cav_id]
    rsu = plan.rsus[cav.rsu]
    twin = load_twin_profile(resolve_intersection(rsu.intersection)).rsu
    signed = _signed(plan)
    certs: dict[bytes, RsuCert] = {}
    if signed:
        folder = Path(plan.cp_certs)
        certs = load_certs(folder / ROOT_FILE, [folder / f"{rid}.crt" for rid in plan.rsus], now_s)
    cp = plan.cp
    encoding = getattr(cp, "encoding", "compact")
    if encoding not in cpm.ENCODINGS:
        raise CertError(f"{plan.source}: cp.encoding: {encoding!r}, expected one of {', '.join(cpm.ENCODINGS)}")
    cfg = VerifierConfig(rsu=cav.rsu, numeric_id=rsu.numeric_id, signed=signed,
                         origin_xy=(float(twin.x_m), float(twin.y_m)), range_m=float(twin.sensor_range_m),
                         accept_age_s=cp.accept_age_s, skew_s=cp.skew_ms / 1e3, replay_window=cp.replay_window,
                         margin_m=cp.plausibility_margin_m, encoding=encoding,
                         max_bytes=None if cp.mode == "raw" or encoding != "compact"
                         else cpm.MAX_OBJECT_MESSAGE_BYTES + cpm.TRAILER_BYTES)
    return CpVerifier(cfg, certs)


# ----------------------------------------------------------------------------- the cost

def _bench_pair(objects: int) -> tuple[CpSigner, CpVerifier, cpm.CpMessage]:
    """The benches' RSU signer and CAV verifier (a fresh PKI in memory) and a message of ``objects`` cars."""
    import time

    from testbed.twin.frame import PerceivedFrame

    now = time.time()
    root_key, root = make_root(now, 600.0)
    key = new_key()
    cert = issue_rsu_cert(root_key, root, "rsu-1", 1, key.public_key(), now, 600.0)
    signer = CpSigner(key, cert)
    z = np.zeros(objects)
    pf = PerceivedFrame(t=1.0, frame=10, rsu_id="rsu-1", track_id=np.arange(objects, dtype=np.int64),
                        category=np.zeros(objects, np.int8), length=z + 4.5, width=z + 1.8, x=z + 1.0, y=z, yaw=z,
                        v=z, v_lon=z, v_lat=z)
    msg = cpm.from_perceived(pf, rsu_id=1, seq=1, origin_xy=(0.0, 0.0))
    v = CpVerifier(VerifierConfig(rsu="rsu-1", numeric_id=1, origin_xy=(0.0, 0.0), range_m=50.0),
                   {signer.digest: _check_rsu_cert(cert, root, now, "bench")})
    return signer, v, msg


def bench(messages: int = 2000, objects: Sequence[int] = (0, 10, 50)) -> list[dict]:
    """Sign and verify costs per message (us: median over ``messages``), a fresh PKI in memory:
    ``python3 -m testbed.nodes.cp_auth`` prints them (docs/kpi.md has this host's figures)."""
    import time

    out = []
    for n in objects:
        signer, v, msg = _bench_pair(n)
        sign_us, check_us, plain_us = [], [], []
        for i in range(messages):
            msg.seq = i + 1  # a new number each time: none is a replay
            buf = cpm.encode(msg, signed=True)
            t_ns = time.time_ns()
            cpm.stamp(buf, t_ns)
            t0 = time.perf_counter_ns()
            signer.sign_into(buf)
            t1 = time.perf_counter_ns()
            data = bytes(buf)
            t2 = time.perf_counter_ns()
            v.check(data, t_ns + 1000)
            t3 = time.perf_counter_ns()
            cpm.decode(data)
            t4 = time.perf_counter_ns()
            sign_us.append((t1 - t0) / 1e3)
            check_us.append((t3 - t2) / 1e3)
            plain_us.append((t4 - t3) / 1e3)
        out.append({"objects": n, "bytes": len(data), "sign_us": float(np.median(sign_us)),
                    "verify_all_checks_us": float(np.median(check_us)), "decode_only_us": float(np.median(plain_us))})
    return out


def bench_cold(messages: int = 100, idle_s: float = 0.05) -> dict:
    """The signature after ``idle_s`` of idleness (a 10 Hz RSU's case), without and with
    :meth:`CpSigner.warm` just before it (us, medians over ``messages``)."""
    import time

    now = time.time()
    root_key, root = make_root(now, 600.0)
    key = new_key()
    signer = CpSigner(key, issue_rsu_cert(root_key, root, "rsu-1", 1, key.public_key(), now, 600.0))
    msg = cpm.CpMessage(rsu_id=1, frame=1, seq=1, t=1.0)
    cold, warmed = [], []
    for _ in range(messages):
        for out, warm in ((cold, False), (warmed, True)):
            time.sleep(idle_s)
            buf = cpm.encode(msg, signed=True)
            if warm:
                signer.warm()
            t0 = time.perf_counter_ns()
            signer.sign_into(buf)
            out.append((time.perf_counter_ns() - t0) / 1e3)
    return {"idle_s": idle_s, "sign_cold_us": float(np.median(cold)), "sign_after_warm_us": float(np.median(warmed))}


def bench_verify_cold(messages: int = 40, idle_s: float = 0.1, objects: int = 10) -> dict:
    """The CAV's checks stage by stage (us, medians over ``messages``), back to back and after ``idle_s``
    of idleness (a 10 Hz CAV meets every message so): the decode, the signature check, the
    plausibility bounds, and one bare ECDSA verify. On a shared VM the idle gap, not our code, sets
    most of it (docs/nodes.md)."""
    import time

    signer, v, msg = _bench_pair(objects)
    assert v.own is not None
    out: dict = {"idle_s": idle_s, "objects": objects}
    for label, gap in (("warm", 0.0), ("after_idle", idle_s)):
        st: dict[str, list[float]] = {"decode": [], "signature": [], "bounds": [], "ecdsa_verify": []}
        for i in range(messages):
            msg.seq = i + 1
            buf = cpm.encode(msg, signed=True)
            t_ns = time.time_ns()
            cpm.stamp(buf, t_ns)
            signer.sign_into(buf)
            data = bytes(buf)
            der = encode_dss_signature(int.from_bytes(data[-64:-32], "big"), int.from_bytes(data[-32:], "big"))
            mv = memoryview(data)
            time.sleep(gap)
            t0 = time.perf_counter_ns()
            m = v._decode(mv, None)
            t1 = time.perf_counter_ns()
            v._check_signature(mv, t_ns + 1000)
            t2 = time.perf_counter_ns()
            v._check_plausible(m, t_ns + 1000, None)
            t3 = time.perf_counter_ns()
            time.sleep(gap)
            t4 = time.perf_counter_ns()
            v.own.public_key.verify(der, data[:-cpm.SIGNATURE_BYTES], _ECDSA)
            t5 = time.perf_counter_ns()
            for k, a, b in (("decode", t0, t1), ("signature", t1, t2), ("bounds", t2, t3), ("ecdsa_verify", t4, t5)):
                st[k].append((b - a) / 1e3)
        out |= {f"{k}_{label}_us": float(np.median(x)) for k, x in st.items()}
    return out


def bench_paired(messages: int = 1000, objects: int = 10, gap_s: float = 0.05) -> dict:
    """CP latency signed against plain, message by message over one zenoh ``udp/`` session pair on
    loopback (no emulated link; the low-latency transport, as default CP), through the RSU's real send
    path (``RsuLogic.send``, a signer or none), alternating which goes first: publish stamp to receipt,
    p50 of each and their difference (ms). Needs zenoh (imported here: the module stays pure)."""
    import tempfile
    import time

    from testbed.nodes import bus
    from testbed.nodes.pki import RunSecrets
    from testbed.nodes.rsu_logic import RsuConfig, RsuLogic
    from testbed.twin.frame import PerceivedFrame

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "s").mkdir(mode=0o700)
        st = stage_cp_pki({"rsu-1": 1}, Path(tmp) / "p", RunSecrets(Path(tmp) / "s").write, time.time(), 600.0)
        signer = load_signer(st.keys["rsu-1"], st.certs["rsu-1"])
    ports = bus.reserve_ports(1)
    ep = bus.endpoint("udp", ports[0])
    lat: dict[bool, list[float]] = {True: [], False: []}

    def on_cp(sample) -> None:
        t = time.time_ns()
        b = sample.payload.to_bytes()
        lat[bool(b[cpm.FLAGS_OFFSET] & cpm.FLAG_SIGNED)].append(
            (t - int.from_bytes(b[cpm.SEND_TIME_OFFSET:cpm.SEND_TIME_OFFSET + 8], "little")) / 1e6)

    pub_s = bus.peer([ep], lowlatency=True)
    sub_s = bus.client_via(ep, lowlatency=True)
    try:
        sub = sub_s.declare_subscriber("ldt/bench/cp", on_cp)
        pub = bus.datagram_publisher(pub_s, "ldt/bench/cp")
        time.sleep(1.0)
        z = np.zeros(objects)
        f = PerceivedFrame(t=1.0, frame=1, rsu_id="rsu-1", track_id=np.arange(objects, dtype=np.int64),
                           category=np.zeros(objects, np.int8), length=z + 4.5, width=z + 1.8, x=z + 1.0, y=z,
                           yaw=z, v=z, v_lon=z, v_lat=z)
        logics = {True: RsuLogic(RsuConfig(numeric_id=1, origin_xy=(0.0, 0.0), signer=signer)),
                  False: RsuLogic(RsuConfig(numeric_id=1, origin_xy=(0.0, 0.0)))}
        for i in range(messages):
            for signed in ((True, False) if i % 2 else (False, True)):
                lg = logics[signed]
                out = lg.encode(f)
                t = time.time_ns()
                pub.put(lg.send(out, t, world_frame=1, run_t=1.0, world_wall_ns=t).data)
                time.sleep(gap_s)
        time.sleep(0.5)
        sub.undeclare()
        pub.undeclare()
    finally:
        sub_s.close()
        pub_s.close()
        bus.release_ports(ports)
    p50 = {k: float(np.median(v)) if v else None for k, v in lat.items()}
    return {"messages": messages, "objects": objects, "received_signed": len(lat[True]),
            "received_plain": len(lat[False]), "p50_signed_ms": p50[True], "p50_plain_ms": p50[False],
            "delta_p50_ms": None if None in p50.values() else p50[True] - p50[False]}


if __name__ == "__main__":
    import sys

    if "--paired" in sys.argv:
        print(bench_paired())
    elif "--verify-cold" in sys.argv:
        print(bench_verify_cold())
    else:
        for row in bench():
            print(row)
        print(bench_cold())
