"""The CAV's agent download: TUF metadata first, chunks over prioritised links, resume, fail-over, verified load.

Who does what: a ``Transport`` fetches one store path (``"tuf/<file>"``,
``"<name>/index"``, ``"<name>/chunk/<k>"``, see ``testbed.bundles.store``) over
one radio link, with a cap on the reply's size that it checks before reading the
reply; the zenoh layer implements it (one session per radio) and prefixes the
key. ``Downloader(transports, TufRoot(...), out_dir=..., route=..., state_dir=...)``
runs ``download(name)``, which returns a ``DownloadResult``: the loaded agent, or
a refusal (the CAV keeps its onboard planner), or a download stopped by its
deadline or minimum rate, or an incomplete one that a later call resumes. It
never raises for a bad bundle, a bad name or a bad link. ``StoreTransport``
serves an ``AgentStore`` in process.

Order of work in ``download(name)`` with a ``TufRoot`` (the distribution of a run):

1. the name: ``NAME_RE`` (at most 100 characters, no ``/``, no leading dot,
   so no ``..``), else a ``bad_name`` result;
2. the trusted root (bootstrap, ``RUN/keys/root.json``) must be signed by the
   pinned key (``security.trust_key``, else the operator's), else ``wrong_key``;
3. python-tuf's ``Updater.refresh`` over ``TufFetcher`` (python-tuf's
   ``FetcherInterface`` over these transports: fail-over, timeouts, caps):
   root, timestamp, snapshot, targets, each verified and persisted in
   ``state_dir`` (the CAV's own folder), so versions only go forward. Refusals:
   ``rollback`` (an older validly signed version), ``expired`` (a frozen or
   old repository), ``mix_and_match`` (metadata of different versions),
   ``bad_signature``, ``hash_mismatch``, ``oversize`` (over the role's cap),
   ``metadata_invalid``;
4. the target ``<name>/image`` (``unknown_target`` if absent) and its custom
   metadata (``testbed.bundles.tuf_repo``): intersection and direction must be
   the CAV's own route (``route``: the plan's CavPlan, not what the RSU's
   selection said), and the agent's traffic side the side of the CAV's world
   (``traffic_side``: its twin profile's; a target naming no side is refused
   too), else ``wrong_target``, before any chunk; an agent version
   lower than one installed before (``state_dir/installed.json``) is
   ``rollback``;
5. the image through the fetcher (``TufFetcher.download_bytes``: python-tuf's,
   the target's length as its cap while reading, without its temporary
   file; then ``TargetFile.verify_length_and_hashes``: what
   ``Updater.download_target`` does, in memory): the fetcher yields the chunks in order, each
   fetched with its signed size as the reply cap and checked against its
   signed sha256 (held chunks of an earlier call come from the partial);
   the read stops at the target's length, and python-tuf checks its length and sha256;
6. every file against the manifest it ships with (``manifest.verify_bytes``)
   and the manifest against the signed custom metadata; the files are written
   to a hidden folder in ``out_dir``, loaded with ``load_bundle`` there, and
   only then renamed to ``out_dir/<name>/`` (a refused bundle never appears
   there).

The selection step, ``select()`` (what a CAV runs first): steps 2-4 on their own, the
metadata refresh and the target chosen from the signed targets' custom metadata for the
CAV's route (``choose_target``: the rule of the RSU's store, applied to signed data), or the
name the scenario forces, checked the same way. It returns a ``Selection`` (the chosen name,
or the refusal's reason, ``NO_AGENT`` when nothing is signed for the route, and its own
stamps: ``metadata_ms``); the next ``download(name)`` then starts at step 5 with that
verified target, so a download's latency runs from the image's request. A later call of
``download`` (a resume) refreshes the metadata itself, as above.

With Ed25519 public key(s) instead of a ``TufRoot`` the downloader runs the
earlier path (``ldt node bench``'s A/B, unit tests of the chunk machinery):
the unsigned index, then the head chunks holding ``manifest.json`` and
``manifest.sig``, whose signature is checked before anything else is fetched.
It binds no route and no version: a run does not use it.

Limits, in every mode: each reply is capped before it is read (a chunk at its
size, a metadata file at its role's cap, the index at ``MAX_INDEX_BYTES``; an
over-size reply is ``oversize``, fetched again elsewhere and refused when it
keeps coming); ``deadline_s`` bounds a download from its first call until it
ends (``deadline``), and after ``min_rate_after_s`` a call whose bytes
delivered fall under ``min_rate_kbps`` stops (``too_slow``): a replier that
trickles each reply just under the chunk timeout cannot hold the CAV. Both
stops keep the verified chunks for a later call.

Links and fail-over: ``transports`` are in priority order (mmWave, Wi-Fi,
cellular). Every request goes to the best transport not in hold-off: a
transport that failed (error, timeout, or a chunk failing its sha256) is
given ``1 + retries_per_transport`` attempts per chunk, then is held off for
``retry_after_s`` while the next one carries on; after the hold-off it is
tried again with one attempt (a probe), and once it delivers it is in good
standing again, so a download returns to mmWave when mmWave comes back
(``failbacks`` counts those returns). A chunk that fails its sha256 is
fetched again (a retry); the same chunk bad ``max_bad_chunk`` times in all is
refused (``hash_mismatch``, or ``truncated`` when every bad copy was short).
A chunk reply starts with its header (``store.frame_chunk``: magic ``LDCK``, index, count,
payload length, chunk size, the bundle name's hash), checked against the chunk asked for and the
index before the sha256, and stripped: a wrong one is a bad copy too (outcome ``bad_header``),
refused as ``bad_chunk_header`` when every bad copy had one. Byte counts (``bytes_total``, per
transport, the log's ``bytes``) are what the link carried, the 32-byte header included.
An error reply from the store (``kind="remote"``) goes straight to the next
transport; for a metadata file it is final (python-tuf reads it as "no such
file": no newer root).

Outages and resume: chunks that passed their sha256 are kept (in memory,
and under ``out_dir/.partial/<name>/`` unless ``persist_partial=False``) and
never fetched again. When no transport is left for a chunk, ``download``
keeps trying (sleeping until the next hold-off ends) for ``outage_wait_s``
seconds (default 0: it returns at once), then returns ``ok=False``,
``reason="incomplete"``, ``resumable=True``; calling ``download(name)``
again (each call starts with every transport in good standing) refreshes the
metadata and, when the signed index is unchanged, continues with the missing
chunks only. A partial on disk is re-checked chunk by chunk, so a restarted
CAV process resumes too. A changed index (a new bundle version) starts over.
On disk a partial is its index, a state file and one sparse ``image`` file
that each chunk is written into at its offset: a chunk torn by a crash, or a
hole, fails its sha256 on reading and is fetched again, so no write needs a
rename. One ``pwrite`` per chunk also costs less CPU than a file per chunk
written and renamed (both measured in docs/nodes.md).

Measured per call (``DownloadResult``): request, index (TUF: metadata
verified), last-byte and loaded stamps (``clock()``, ns; ``time.time_ns`` by
default), bytes received per link, verified chunks per link, retries,
fail-overs, re-requested chunks, and one log row per request
(``CHUNK_LOG_COLUMNS``; ``chunk`` -1 for the index and metadata) for Parquet.

A ``Downloader`` runs one download at a time (not thread-safe).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from securesystemslib.signer import SSlibKey
from tuf.api import exceptions as tuf_errors
from tuf.api.metadata import Metadata, Root
from tuf.ngclient import FetcherInterface, Updater, UpdaterConfig

from testbed.bundles.manifest import (
    MANIFEST,
    SIGNATURE,
    TRAFFIC_SIDES,
    BundleError,
    read_manifest,
    route_problem,
    traffic_side_problem,
    verify_bytes,
)
from testbed.bundles.signing import (
    SIG_MAX_BYTES,
    SignatureError,
    load_public_key,
    verify_manifest_signature,
)
from testbed.bundles.store import (
    CHUNK_HEADER_BYTES,
    INDEX_FORMAT,
    INDEX_VERSION,
    MAX_NAME,
    NAME_RE,
    TUF_DIR,
    ChunkHeaderError,
    StoreError,
    choose_target,
    image_order,
    normalize_intersection,
    unframe_chunk,
)
from testbed.bundles.tuf_repo import custom_of, target_path
from testbed.errors import UserError
from testbed.rl.bundle import LoadedAgent, load_bundle

__all__ = [
    "Transport",
    "TransportError",
    "TransportTimeout",
    "StoreTransport",
    "TufRoot",
    "TufFetcher",
    "Downloader",
    "DownloadResult",
    "Selection",
    "choose_target",
    "NO_AGENT",
    "REFUSALS",
    "warm_up",
    "STOPS",
    "REASONS",
    "CHUNK_LOG_COLUMNS",
]

log = logging.getLogger(__name__)

#: reasons that mean "do not use this bundle" (the CAV keeps its onboard planner); see the module doc
REFUSALS = ("unsigned", "malformed_signature", "wrong_key", "bad_signature", "hash_mismatch", "truncated",
            "index_inconsistent", "load_failed", "rollback", "expired", "mix_and_match", "metadata_invalid",
            "unknown_target", "wrong_target", "oversize", "bad_name", "bad_chunk_header")
#: reasons of a download stopped by its limits (verified chunks kept; not retried by this call's caller)
STOPS = ("deadline", "too_slow")
#: reasons of a download that did not finish but may be resumed
INCOMPLETE = ("unavailable", "incomplete")
#: reason of a download that failed inside the downloader itself (a bug: the row says so, the thread lives)
INTERNAL = "internal_error"
#: reason of a selection whose signed targets hold no agent for the CAV's route (``Downloader.select``)
NO_AGENT = "no agent offered"
#: every reason a ``DownloadResult`` (and the ``downloads`` table) may carry
REASONS = (*REFUSALS, *STOPS, *INCOMPLETE, INTERNAL)
#: columns of ``DownloadResult.chunk_log``; ``chunk`` is -1 for the index
CHUNK_LOG_COLUMNS = ("name", "chunk", "key", "transport", "bytes", "t_request_ns", "t_done_ns", "attempt", "outcome")
#: outcomes in the chunk log
OUTCOMES = ("ok", "timeout", "unreachable", "error", "remote", "bad_hash", "short", "oversize", "bad_header")

MAX_MANIFEST_BYTES = 1024 * 1024
#: the (unsigned) transfer index of the Ed25519 path: 50 chunks are ~4 kB; a larger reply is not read
MAX_INDEX_BYTES = 1024 * 1024
#: caps per TUF metadata file (python-tuf's own defaults are 512 kB..5 MB; a run's files are a few kB)
METADATA_CAPS = {"root": 64 * 1024, "timestamp": 16 * 1024, "snapshot": 64 * 1024, "targets": 2 * 1024 * 1024}
#: where the fetcher finds metadata and targets (store paths; see ``testbed.bundles.store``)
METADATA_BASE, TARGET_BASE = f"{TUF_DIR}/", "targets/"
_HEX64 = re.compile(r"[0-9a-f]{64}")
_SIG_REASON = {"unsigned": "unsigned", "malformed": "malformed_signature", "wrong_key": "wrong_key",
               "bad_signature": "bad_signature"}


# --------------------------------------------------------------------------
# transports


class TransportError(Exception):
    """A fetch that returned no bytes. ``kind``: ``timeout``, ``unreachable`` (link down, no route),
    ``remote`` (the store answered with an error, e.g. unknown bundle), ``oversize`` (the reply is
    larger than the cap the caller gave; it was not read) or ``error`` (anything else)."""

    KINDS = ("timeout", "unreachable", "remote", "error", "oversize")

    def __init__(self, message: str, *, kind: str = "error") -> None:
        if kind not in self.KINDS:
            raise ValueError(f"TransportError kind {kind!r}; allowed: {self.KINDS}")
        self.kind = kind
        super().__init__(message)


class TransportTimeout(TransportError):
    """No reply within the timeout."""

    def __init__(self, message: str) -> None:
        super().__init__(message, kind="timeout")


@runtime_checkable
class Transport(Protocol):
    """One radio link to an agent store. ``name``: the link ("mmwave", "wifi", "cellular").

    A transport that pipelines may also offer ``prefetch(key, timeout_s)`` (send a query now,
    hand its reply to a later ``fetch``) and ``chunk_count(name, count)`` (the index was read:
    bundle ``name`` has ``count`` chunks); the downloader calls them where present."""

    name: str

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        """The store's reply to ``key``; ``TransportError`` on timeout, no route or an error reply,
        kind ``oversize`` (unread) for a reply over ``max_bytes``."""
        ...


class StoreTransport:
    """An ``AgentStore`` answered in process (tests, single-process runs): its ``StoreError`` becomes a remote error."""

    def __init__(self, store: Any, name: str = "local") -> None:
        self.store = store
        self.name = name

    def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
        try:
            data = self.store.answer(key)
        except StoreError as e:
            raise TransportError(str(e), kind="remote") from None
        if max_bytes is not None and len(data) > max_bytes:
            raise TransportError(f"{self.name}: reply of {len(data)} B over the cap of {max_bytes} B", kind="oversize")
        return data


# --------------------------------------------------------------------------
# result


@dataclass
class DownloadResult:
    """One ``download`` call. Stamps in ns of the downloader's clock; None where that point was not reached."""

    name: str
    ok: bool
    reason: str | None  # None when ok; one of REASONS
    detail: str = ""
    refused: bool = False  # a security or integrity refusal: do not retry this bundle as is
    stopped: bool = False  # the deadline or the minimum rate ended it (reason in STOPS)
    resumable: bool = False  # incomplete: call download(name) again to continue
    t_request_ns: int = 0
    t_first_request_ns: int = 0  # the first call of a resumed download
    t_index_ns: int | None = None
    t_last_byte_ns: int | None = None
    t_loaded_ns: int | None = None
    bytes_total: int = 0  # reply bytes received in this call over all links (index, bad chunks, chunk headers included)
    image_bytes: int | None = None  # the transfer image: the bundle's files
    bytes_per_transport: dict[str, int] = field(default_factory=dict)
    chunks_per_transport: dict[str, int] = field(default_factory=dict)  # verified chunks
    chunk_count: int | None = None
    chunks_resumed: int = 0  # verified chunks held from an earlier call
    retries: int = 0  # requests that did not deliver a verified chunk
    failovers: int = 0  # moves to another transport after a failure
    failbacks: int = 0  # returns to a higher-priority transport
    refetched_chunks: int = 0  # chunks requested more than once in this call (the one in flight at a failure)
    wait_ns: int = 0  # time inside ``Transport.fetch`` this call (waiting for replies); the rest is the CAV's own
    key_id: str | None = None
    path: Path | None = None
    agent: LoadedAgent | None = None
    chunk_log: list[dict[str, Any]] = field(default_factory=list)

    @property
    def latency_to_last_byte_ms(self) -> float | None:
        """Request to the last byte of the image, this call."""
        return None if self.t_last_byte_ns is None else (self.t_last_byte_ns - self.t_request_ns) / 1e6

    @property
    def latency_to_loaded_ms(self) -> float | None:
        """Request to a verified, loaded agent, this call."""
        return None if self.t_loaded_ns is None else (self.t_loaded_ns - self.t_request_ns) / 1e6

    @property
    def work_ms(self) -> float | None:
        """Request to the last byte less the time spent waiting for replies (``wait_ns``): the
        downloader's own work on this call's path (checks, hashing, writing the partial, python-tuf),
        which adds to the link's time where the pipeline runs dry behind it (docs/nodes.md)."""
        last = self.latency_to_last_byte_ms
        return None if last is None else last - self.wait_ns / 1e6

    @property
    def rate_mbps(self) -> float | None:
        """bytes_total * 8 / (t_last_byte - t_request), in Mbit/s."""
        if self.t_last_byte_ns is None or self.t_last_byte_ns <= self.t_request_ns:
            return None
        return self.bytes_total * 8 / ((self.t_last_byte_ns - self.t_request_ns) / 1e9) / 1e6

    def summary(self) -> dict[str, Any]:
        """One flat row (no agent, no log) for a results table."""
        row = {k: getattr(self, k) for k in (
            "name", "ok", "reason", "detail", "refused", "stopped", "resumable", "t_request_ns", "t_first_request_ns",
            "t_index_ns", "t_last_byte_ns", "t_loaded_ns", "bytes_total", "image_bytes", "chunk_count",
            "chunks_resumed", "retries", "failovers", "failbacks", "refetched_chunks", "key_id")}
        row["path"] = None if self.path is None else str(self.path)
        row["bytes_per_transport"] = json.dumps(self.bytes_per_transport, sort_keys=True)
        row["chunks_per_transport"] = json.dumps(self.chunks_per_transport, sort_keys=True)
        row["latency_to_last_byte_ms"] = self.latency_to_last_byte_ms
        row["latency_to_loaded_ms"] = self.latency_to_loaded_ms
        row["rate_mbps"] = self.rate_mbps
        return row


@dataclass
class Selection:
    """One ``Downloader.select`` call: the TUF metadata refresh and the target chosen from it.

    ``name``: the bundle chosen (the signed targets' entry for the CAV's route), None when there is
    none or the metadata was refused; ``reason``: None when chosen, else one of ``REASONS`` or
    ``NO_AGENT`` (the signed targets offer nothing for this route). Stamps in ns of the downloader's
    clock; ``chunk_log``: one row per metadata request (``CHUNK_LOG_COLUMNS``, chunk -1)."""

    name: str | None
    reason: str | None
    detail: str = ""
    refused: bool = False
    t_start_ns: int = 0
    t_done_ns: int = 0
    bytes_total: int = 0
    chunk_log: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.reason is None

    @property
    def metadata_ms(self) -> float:
        """The selection step: metadata refreshed and verified, target chosen and checked (ms)."""
        return (self.t_done_ns - self.t_start_ns) / 1e6


# --------------------------------------------------------------------------
# internals


class _Ended(Exception):
    """A download call ended with ``reason`` (one of ``REASONS``, when the subclass names them)."""

    REASONS: frozenset[str] | None = None

    def __init__(self, reason: str, detail: str) -> None:
        assert self.REASONS is None or reason in self.REASONS, reason
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}")


class _Refused(_Ended):
    REASONS = frozenset(REFUSALS)


class _Incomplete(_Ended):
    pass


class _Stopped(_Ended):
    REASONS = frozenset(STOPS)


class _Remote(Exception):
    """A store's error reply to a request whose error is an answer (a metadata file it does not have)."""


@dataclass
class _Partial:
    index: dict[str, Any]
    index_bytes: bytes
    chunks: dict[int, bytes]
    t_first_request_ns: int


@dataclass
class _Run:
    name: str
    result: DownloadResult
    started_ns: int = 0  # the first call of this download (the deadline runs from it)
    requested: dict[int, int] = field(default_factory=dict)
    last_failed: str | None = None
    last_ok: str | None = None
    outage_since: int | None = None
    outage_rounds: int = 0
    image_fd: int | None = None  # the partial's image file, open while this call writes chunks into it


def _parse_index(name: str, data: bytes, max_bytes: int) -> dict[str, Any]:
    """The index as a dict, checked for shape and internal consistency; ``_Refused`` otherwise."""

    def bad(msg: str) -> _Refused:
        return _Refused("index_inconsistent", f"index of {name}: {msg}")

    try:
        ix = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise bad(f"not valid JSON ({e})") from None
    if not isinstance(ix, dict):
        raise bad("not a JSON object")
    if ix.get("format") != INDEX_FORMAT or ix.get("version") != INDEX_VERSION:
        raise bad(f"format {ix.get('format')!r} version {ix.get('version')!r}, "
                  f"expected {INDEX_FORMAT!r} {INDEX_VERSION}")
    if ix.get("name") != name:
        raise bad(f"names bundle {ix.get('name')!r}")

    def integer(key: str, lo: int, hi: int) -> int:
        v = ix.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise bad(f"{key} {v!r}; expected an integer {lo}..{hi}")
        return v

    total = integer("total_bytes", 1, max_bytes)
    size = integer("chunk_size", 1024, 64 * 1024 * 1024)
    count = integer("chunk_count", 1, 1 << 30)
    if count != math.ceil(total / size):
        raise bad(f"chunk_count {count} but {total} bytes in chunks of {size} make {math.ceil(total / size)}")
    hashes = ix.get("chunk_sha256")
    if (not isinstance(hashes, list) or len(hashes) != count
            or not all(isinstance(h, str) and _HEX64.fullmatch(h) for h in hashes)):
        raise bad(f"chunk_sha256 must list {count} sha256 hex digests")
    if not isinstance(ix.get("image_sha256"), str) or not _HEX64.fullmatch(ix["image_sha256"]):
        raise bad("image_sha256 must be a sha256 hex digest")
    files = ix.get("files")
    if not isinstance(files, list) or not files:
        raise bad("files must be a non-empty list")
    pos, seen = 0, set()
    for f in files:
        if not isinstance(f, dict) or not isinstance(f.get("name"), str) or not NAME_RE.fullmatch(f["name"]):
            raise bad(f"file entry {f!r}: needs a plain file name")
        if f["name"] in seen:
            raise bad(f"lists {f['name']} twice")
        seen.add(f["name"])
        nbytes = f.get("bytes")
        if f.get("offset") != pos or not isinstance(nbytes, int) or isinstance(nbytes, bool) or nbytes < 0:
            raise bad(f"file {f['name']}: offset {f.get('offset')!r} bytes {nbytes!r}; files must be contiguous from 0")
        pos += f["bytes"]
    if pos != total:
        raise bad(f"files add up to {pos} bytes, total_bytes says {total}")
    if files[0]["name"] != MANIFEST or not 0 < files[0]["bytes"] <= MAX_MANIFEST_BYTES:
        raise bad(f"the image must start with {MANIFEST} (1 B..{MAX_MANIFEST_BYTES} B)")
    sig = [f for f in files if f["name"] == SIGNATURE]
    if sig and (files[1]["name"] != SIGNATURE or not 0 < sig[0]["bytes"] <= SIG_MAX_BYTES):
        raise bad(f"{SIGNATURE} must follow {MANIFEST} (1 B..{SIG_MAX_BYTES} B)")
    return ix


def _chunk_span(ix: dict[str, Any], k: int) -> tuple[int, int]:
    """(offset in the image, bytes) of chunk ``k`` of a parsed index (the last one is shorter)."""
    offset = k * ix["chunk_size"]
    return offset, min(ix["chunk_size"], ix["total_bytes"] - offset)


def _expected_timeout(timeouts: float | Mapping[str, float], name: str) -> float:
    if isinstance(timeouts, Mapping):
        return float(timeouts[name])
    return float(timeouts)


# --------------------------------------------------------------------------
# TUF


@dataclass(frozen=True)
class TufRoot:
    """What a CAV trusts before it has seen the repository: the bootstrap ``root.json`` and the key(s)
    that must have signed it (``pinned``; empty: the root's own signature is the trust)."""

    root: bytes
    pinned: tuple[Ed25519PublicKey, ...] = ()

    @classmethod
    def load(cls, root_path: str | Path, pinned_key: str | Path | None = None) -> TufRoot:
        """The root metadata file at ``root_path``, pinned to the public key file ``pinned_key``."""
        p = Path(root_path)
        try:
            data = p.read_bytes()
        except OSError as e:
            raise UserError(f"trusted TUF root {p}: {e}") from None
        return cls(data, () if pinned_key is None else (load_public_key(pinned_key),))


def _check_root(trust: TufRoot) -> int:
    """The bootstrap root's version; ``_Refused`` unless it parses and a pinned key signed it."""
    try:
        md = Metadata[Root].from_bytes(trust.root)
        if not isinstance(md.signed, Root):
            raise ValueError("not root metadata")
    except Exception as e:  # noqa: BLE001 - whatever the parser raises, the root is unusable
        raise _Refused("metadata_invalid", f"the trusted root cannot be read: {e}") from None
    if not trust.pinned:
        return md.signed.version
    keyids = set(md.signed.roles[Root.type].keyids)
    for pub in trust.pinned:
        kid = SSlibKey.from_crypto(pub).keyid
        if kid in keyids and kid in md.signatures:
            try:
                md.signed.get_key(kid).verify_signature(md.signatures[kid], md.signed_bytes)
                return md.signed.version
            except Exception:  # noqa: BLE001 - securesystemslib's verification errors
                continue
    raise _Refused("wrong_key", "the trusted root is not signed by the pinned key "
                   f"({', '.join(SSlibKey.from_crypto(k).keyid[:16] + '...' for k in trust.pinned)})")


_MIX = re.compile(r"^Expected (snapshot version|\S+ v\d+, got v\d+)")


def _tuf_refusal(e: Exception) -> _Refused | _Incomplete | None:
    """python-tuf's verdict as a refusal (or, for a missing file, a resumable ``unavailable``)."""
    if isinstance(e, tuf_errors.ExpiredMetadataError):
        return _Refused("expired", str(e))
    if isinstance(e, tuf_errors.BadVersionNumberError):
        return _Refused("mix_and_match" if _MIX.match(str(e)) else "rollback", str(e))
    if isinstance(e, tuf_errors.UnsignedMetadataError):
        return _Refused("bad_signature", str(e))
    if isinstance(e, tuf_errors.LengthOrHashMismatchError):
        return _Refused("hash_mismatch", str(e))
    if isinstance(e, tuf_errors.DownloadLengthMismatchError):
        return _Refused("oversize", str(e))
    if isinstance(e, tuf_errors.DownloadHTTPError):
        return _Incomplete("unavailable", f"the store has no such metadata: {e}")
    if isinstance(e, tuf_errors.RepositoryError):
        return _Refused("metadata_invalid", str(e))
    if isinstance(e, tuf_errors.DownloadError):
        cause = e.__cause__
        if isinstance(cause, (_Refused, _Incomplete, _Stopped)):
            return cause  # type: ignore[return-value]
        return _Incomplete("unavailable", str(e))
    return None


class TufFetcher(FetcherInterface):
    """python-tuf's fetcher over the downloader's transports: a metadata URL (``tuf/<file>``) is one
    request with fail-over and its role's cap; a target URL (``targets/<name>/image``) yields the image's
    chunks in order, each fetched (or taken from the partial) and checked against its signed sha256.

    Generators, so that the downloader's own verdicts (``_Refused``, ``_Stopped``, ...) pass through
    python-tuf unwrapped; a store's error reply to a metadata file is python-tuf's 404."""

    def __init__(self, downloader: Downloader, run: _Run) -> None:
        self.dl, self.run = downloader, run
        self.part: _Partial | None = None

    def _fetch(self, url: str) -> Iterator[bytes]:
        if url.startswith(METADATA_BASE):
            file = url[len(METADATA_BASE):]
            role = file.rsplit(".", 2)[-2] if file.count(".") >= 1 else ""
            cap = METADATA_CAPS.get(role, METADATA_CAPS["timestamp"])
            try:
                data, _ = self.dl._get(self.run, url, -1, None, cap=cap, remote_final=True)
            except _Remote as e:
                raise tuf_errors.DownloadHTTPError(str(e), 404) from None
            yield data
            return
        if url == TARGET_BASE + target_path(self.run.name) and self.part is not None:
            part = self.part
            for k in range(part.index["chunk_count"]):
                if k not in part.chunks:
                    self.dl._chunk(self.run, part, k)
                yield part.chunks[k]
            return
        raise tuf_errors.DownloadHTTPError(f"no such path {url[:120]!r}", 404)

    def download_bytes(self, url: str, max_length: int) -> bytes:
        """python-tuf's ``download_bytes`` (its ``fetch`` and its length cap while reading, the same
        errors), for metadata and the image, without its temporary file: python-tuf's
        ``download_file`` writes every chunk to a file and reads it all back, for the image 2 x 11.8 MB
        of copying on the CAV's download thread between chunks, behind which the chunks already
        received queued up on a busy 2-core host (docs/nodes.md). The chunks are joined once, after
        the last one."""
        parts: list[bytes] = []
        received = 0
        for chunk in self.fetch(url):
            received += len(chunk)
            if received > max_length:
                raise tuf_errors.DownloadLengthMismatchError(
                    f"Downloaded {received} bytes exceeding the maximum allowed length of {max_length}")
            parts.append(chunk)
        return b"".join(parts)


# --------------------------------------------------------------------------
# the downloader


class Downloader:
    """Downloads agent bundles over ``transports`` (priority order) and loads what ``trusted`` vouches for.

    ``trusted``: a ``TufRoot`` (TUF: the distribution of a run), or, for the Ed25519 path (see the module
    doc), an Ed25519 public key, several (key rotation), or the path of a public key file.
    ``route``: (intersection, direction[, approach]) the CAV is about to drive; with TUF an agent for another
    route is refused (None: not checked; the approach binds only an agent that names one,
    ``manifest.route_problem``). ``traffic_side``: the side of the road the CAV's world drives on
    (its twin profile's ``traffic_side``); with TUF an agent signed for the other side, or naming
    none, is refused (``wrong_target``; None: not checked). ``state_dir``: the CAV's own folder for
    the trusted TUF metadata and the installed agent versions (default ``out_dir/.tuf-state``; a
    folder that outlives runs keeps versions going forward across runs). ``deadline_s``: a
    download's limit from its first call (None: none).
    ``min_rate_kbps``: after ``min_rate_after_s`` of a call, the rate under which it stops (None: none).
    ``out_dir``: where verified bundles are written (``out_dir/<name>/``) and partials kept.
    ``chunk_timeout_s``: the timeout handed to ``Transport.fetch`` per request (s), one value or one per
    transport name (cellular is slower). ``retries_per_transport``: further attempts at one request on
    a transport in good standing before failing over (0: fail over at the first failure).
    ``retry_after_s``: hold-off of a failed transport before it is probed again (s).
    ``max_bad_chunk``: copies of one chunk that fail their sha256 before the bundle is refused.
    ``outage_wait_s``: how long to keep trying when every transport is down, before returning
    ``incomplete`` (s; 0 = return at once). ``persist_partial``: keep verified chunks on disk too.
    ``max_bundle_bytes``: an index announcing more is refused. ``clock``: ns; ``sleep``: seconds.
    """

    def __init__(
        self,
        transports: Sequence[Transport],
        trusted: TufRoot | Ed25519PublicKey | Sequence[Ed25519PublicKey] | str | Path,
        *,
        out_dir: str | Path,
        route: tuple[Any, str] | None = None,
        traffic_side: str | None = None,
        state_dir: str | Path | None = None,
        deadline_s: float | None = None,
        min_rate_kbps: float | None = None,
        min_rate_after_s: float = 3.0,
        chunk_timeout_s: float | Mapping[str, float] = 2.0,
        retries_per_transport: int = 1,
        retry_after_s: float = 1.0,
        max_bad_chunk: int = 3,
        outage_wait_s: float = 0.0,
        persist_partial: bool = True,
        max_bundle_bytes: int = 256 * 1024 * 1024,
        clock: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.transports = list(transports)
        if not self.transports:
            raise UserError("Downloader: at least one transport is needed")
        names = [t.name for t in self.transports]
        if len(set(names)) != len(names):
            raise UserError(f"Downloader: transport names must be unique, got {names}")
        if isinstance(trusted, (str, Path)):
            trusted = load_public_key(trusted)
        self.tuf = trusted if isinstance(trusted, TufRoot) else None
        self.trusted_key = None if self.tuf is not None else trusted
        self.out_dir = Path(out_dir)
        self.route = None if route is None else (normalize_intersection(route[0]), str(route[1]).strip().lower(),
                                                 *(() if len(route) < 3 or route[2] is None else (str(route[2]),)))
        if traffic_side is not None and traffic_side not in TRAFFIC_SIDES:
            raise UserError(f"Downloader: traffic_side {traffic_side!r}; allowed: {', '.join(TRAFFIC_SIDES)}")
        self.traffic_side = traffic_side
        self.state_dir = Path(state_dir) if state_dir is not None else self.out_dir / ".tuf-state"
        if (deadline_s is not None and not deadline_s > 0) or (min_rate_kbps is not None and not min_rate_kbps > 0) \
                or min_rate_after_s < 0:
            raise UserError("Downloader: deadline_s and min_rate_kbps must be > 0 (or None), min_rate_after_s >= 0")
        self.deadline_s = deadline_s
        self.min_rate_kbps = min_rate_kbps
        self.min_rate_after_s = float(min_rate_after_s)
        self._started: dict[str, int] = {}  # name -> the first call's stamp of a download not yet ended
        # the bootstrap root is fixed for this downloader: checked once, here, before any request (a
        # refusal is kept for download() to report as a row)
        self._root: int | _Refused | None = None
        if self.tuf is not None:
            try:
                self._root = _check_root(self.tuf)
            except _Refused as e:
                self._root = e
        if isinstance(chunk_timeout_s, Mapping):
            missing = sorted(set(names) - set(chunk_timeout_s))
            if missing:
                raise UserError(f"Downloader: chunk_timeout_s has no value for transport(s) {missing}")
        if retries_per_transport < 0 or max_bad_chunk < 1 or retry_after_s < 0 or outage_wait_s < 0:
            raise UserError("Downloader: retries_per_transport >= 0, max_bad_chunk >= 1, retry_after_s >= 0 and "
                            "outage_wait_s >= 0 are required")
        self.chunk_timeout_s = chunk_timeout_s
        self.retries_per_transport = int(retries_per_transport)
        self.retry_after_s = float(retry_after_s)
        self.max_bad_chunk = int(max_bad_chunk)
        self.outage_wait_s = float(outage_wait_s)
        self.persist_partial = bool(persist_partial)
        self.max_bundle_bytes = int(max_bundle_bytes)
        self.clock = clock
        self.sleep = sleep
        self._priority = {n: i for i, n in enumerate(names)}
        self._failed_at: dict[str, int | None] = {n: None for n in names}
        self._partials: dict[str, _Partial] = {}
        # the target the last ``select`` verified, for the next ``download`` of it (name -> (TargetFile,
        # generation)); a later ``select`` makes the older choice stale
        self._selected: dict[str, tuple[Any, int]] = {}
        self._generation = 0

    # ------------------------------------------------------------------ partial state

    def _partial_dir(self, name: str) -> Path:
        return self.out_dir / ".partial" / name

    def held_chunks(self, name: str) -> list[int]:
        """Chunks of ``name`` verified and kept from earlier calls (memory or disk)."""
        p = self._partials.get(name) or self._load_partial(name)
        return sorted(p.chunks) if p else []

    def forget(self, name: str) -> None:
        """Drop the partial state of ``name`` (memory and disk)."""
        self._partials.pop(name, None)
        d = self._partial_dir(name)
        shutil.rmtree(d, ignore_errors=True)
        try:
            d.parent.rmdir()  # only when no other partial is left
        except OSError:
            pass

    def _partial_on_disk(self, name: str) -> bool:
        return self.persist_partial and (self._partial_dir(name) / "index.json").is_file()

    def _load_partial(self, name: str) -> _Partial | None:
        d = self._partial_dir(name)
        if not self._partial_on_disk(name):
            return None
        try:
            meta = json.loads((d / "state.json").read_text())
            index_bytes = (d / "index.json").read_bytes()
            ix = _parse_index(name, index_bytes, self.max_bundle_bytes)
        except (OSError, ValueError, _Refused):
            shutil.rmtree(d, ignore_errors=True)
            return None
        chunks = {}
        try:
            image = (d / "image").read_bytes()
        except OSError:
            image = b""
        for k, want in enumerate(ix["chunk_sha256"]):
            offset, size = _chunk_span(ix, k)
            data = image[offset: offset + size]
            if len(data) == size and hashlib.sha256(data).hexdigest() == want:
                chunks[k] = data
        part = _Partial(ix, index_bytes, chunks, int(meta.get("t_first_request_ns", 0)))
        self._partials[name] = part
        return part

    def _save_index(self, name: str, part: _Partial) -> None:
        if not self.persist_partial:
            return
        d = self._partial_dir(name)
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True, exist_ok=True)
        (d / "index.json").write_bytes(part.index_bytes)
        (d / "state.json").write_text(json.dumps({"t_first_request_ns": part.t_first_request_ns}))

    def _save_chunk(self, run: _Run, offset: int, data: bytes | memoryview) -> None:
        """One ``pwrite`` into the partial's image; the file stays open for the rest of the call
        (``download`` closes it)."""
        if not self.persist_partial:
            return
        if run.image_fd is None:
            run.image_fd = os.open(self._partial_dir(run.name) / "image", os.O_WRONLY | os.O_CREAT, 0o644)
        os.pwrite(run.image_fd, data, offset)

    # ------------------------------------------------------------------ requests

    def _eligible(self, name: str, now: int) -> bool:
        t = self._failed_at[name]
        return t is None or now - t >= self.retry_after_s * 1e9

    def _row(self, run: _Run, chunk: int, key: str, tr: str, nbytes: int, t0: int, t1: int, attempt: int,
             outcome: str) -> None:
        run.result.chunk_log.append({"name": run.name, "chunk": chunk, "key": key, "transport": tr, "bytes": nbytes,
                                     "t_request_ns": t0, "t_done_ns": t1, "attempt": attempt, "outcome": outcome})

    def _pace(self, run: _Run) -> float:
        """``_Stopped`` past the deadline or under the minimum rate; else the seconds left (inf: no deadline)."""
        now = self.clock()
        left = math.inf
        if self.deadline_s is not None:
            spent = (now - run.started_ns) / 1e9
            left = self.deadline_s - spent
            if left <= 0:
                raise _Stopped("deadline", f"{run.name}: not done {spent:.1f} s after its first request "
                               f"(deadline {self.deadline_s:g} s)")
        if self.min_rate_kbps is not None:
            call_s = (now - run.result.t_request_ns) / 1e9
            if call_s > self.min_rate_after_s:
                kbps = run.result.bytes_total * 8 / call_s / 1e3
                if kbps < self.min_rate_kbps:
                    raise _Stopped("too_slow", f"{run.name}: {kbps:.1f} kbit/s over {call_s:.1f} s, under the "
                                   f"minimum of {self.min_rate_kbps:g} kbit/s")
        return left

    def _get(self, run: _Run, key: str, chunk: int, expect: tuple[int, str] | None, *, cap: int | None = None,
             remote_final: bool = False, frame: tuple[int, int] | None = None) -> tuple[bytes, str]:
        """Fetch ``key`` over the best transport, failing over; check (size, sha256) when given.

        ``cap``: the largest reply read (default: the expected size, plus the chunk header with
        ``frame``); a store's error reply raises ``_Remote`` at once when ``remote_final``. ``frame``:
        (chunk count, chunk size) of a chunk reply, whose header (``store.unframe_chunk``) must name
        chunk ``chunk`` of ``run.name`` and the expected size; it is stripped (the sha256 is over the
        chunk's own bytes) and a wrong one is a bad reply (``bad_header``), as a bad hash is."""
        res = run.result
        cap = expect[0] + (CHUNK_HEADER_BYTES if frame is not None else 0) if expect is not None else cap
        spent: set[str] = set()
        attempt = bad = 0
        all_short = all_oversize = all_header = True
        last_error = "no transport tried"
        run.requested[chunk] = run.requested.get(chunk, 0)
        while True:
            left = self._pace(run)
            now = self.clock()
            cands = [t for t in self.transports if t.name not in spent and self._eligible(t.name, now)]
            if not cands:
                if bad and all_oversize:
                    raise _Refused("oversize", f"every reply to {key[:120]} was over its cap of {cap} B")
                if run.outage_since is None:
                    run.outage_since = now
                run.outage_rounds += 1
                waited_s = (now - run.outage_since) / 1e9
                cap_rounds = 10 + math.ceil(self.outage_wait_s / max(self.retry_after_s, 1e-3))
                if waited_s >= self.outage_wait_s or run.outage_rounds > cap_rounds:
                    what = "the index" if chunk < 0 else f"chunk {chunk}"
                    raise _Incomplete("unavailable" if chunk < 0 else "incomplete",
                                      f"no transport delivered {what} of {run.name} ({last_error})")
                ends = [t + self.retry_after_s * 1e9 for t in self._failed_at.values() if t is not None]
                wait_s = max(0.0, (min(ends) - now) / 1e9) if ends else self.retry_after_s
                wait_s = min(max(wait_s, 1e-3), max(self.outage_wait_s - waited_s, 1e-3), max(left, 1e-3))
                self.sleep(wait_s)
                spent.clear()
                continue
            tr = cands[0]
            budget = 1 if self._failed_at[tr.name] is not None else 1 + self.retries_per_transport
            for _ in range(budget):
                left = self._pace(run)
                attempt += 1
                if run.last_failed is not None and run.last_failed != tr.name:
                    res.failovers += 1
                    run.last_failed = None
                run.requested[chunk] += 1
                timeout = min(_expected_timeout(self.chunk_timeout_s, tr.name), max(left, 1e-3))
                t0 = self.clock()
                try:
                    data = tr.fetch(key, timeout, max_bytes=cap)
                except TransportError as e:
                    t1 = self.clock()
                    res.wait_ns += t1 - t0
                    self._row(run, chunk, key, tr.name, 0, t0, t1, attempt, e.kind)
                    if e.kind == "remote" and remote_final:  # an answer ("no such file"), not a failure
                        raise _Remote(str(e)) from None
                    res.retries += 1
                    run.last_failed = tr.name
                    last_error = f"{tr.name}: {e.kind}: {e}"
                    if e.kind == "oversize":
                        bad += 1
                        all_short = all_header = False
                        if bad >= self.max_bad_chunk:
                            raise _Refused("oversize", f"{key[:120]}: {bad} replies over the cap of {cap} B") from None
                        continue
                    all_oversize = False
                    if e.kind == "remote":
                        break
                    continue
                t1 = self.clock()
                res.wait_ns += t1 - t0
                data = bytes(data)
                received = len(data)  # on the link: a chunk's header included
                res.bytes_total += received
                res.bytes_per_transport[tr.name] = res.bytes_per_transport.get(tr.name, 0) + received
                outcome = "ok"
                if cap is not None and len(data) > cap:
                    outcome = "oversize"  # a transport that did not apply the cap: refused all the same
                elif expect is not None:
                    size, sha = expect
                    if frame is not None:
                        try:
                            # a view: the payload is not copied again (hashed, written, joined as it is)
                            data = unframe_chunk(memoryview(data), run.name, chunk, frame[0], frame[1], size)
                        except ChunkHeaderError as e:
                            outcome, header_error = "bad_header", str(e)
                    if outcome != "ok":
                        pass
                    elif len(data) < size:
                        outcome = "short"
                    elif len(data) != size or hashlib.sha256(data).hexdigest() != sha:
                        outcome = "bad_hash"
                self._row(run, chunk, key, tr.name, received, t0, t1, attempt, outcome)
                if outcome == "ok":
                    if self._failed_at[tr.name] is not None:
                        self._failed_at[tr.name] = None
                    if run.last_ok is not None and self._priority[tr.name] < self._priority[run.last_ok]:
                        res.failbacks += 1
                    run.last_ok = tr.name
                    run.last_failed = None
                    run.outage_since = None
                    run.outage_rounds = 0
                    return data, tr.name
                res.retries += 1
                bad += 1
                all_short = all_short and outcome == "short"
                all_oversize = all_oversize and outcome == "oversize"
                all_header = all_header and outcome == "bad_header"
                run.last_failed = tr.name
                last_error = f"{tr.name}: {outcome}" + (f" ({header_error})" if outcome == "bad_header" else "")
                if bad >= self.max_bad_chunk:
                    if all_oversize:
                        raise _Refused("oversize", f"{key[:120]}: {bad} replies over the cap of {cap} B")
                    if all_header:
                        raise _Refused("bad_chunk_header", f"chunk {chunk} of {run.name}: {bad} replies whose "
                                       f"header is not the chunk asked for (last: {header_error})")
                    if all_short:
                        raise _Refused("truncated", f"chunk {chunk} of {run.name} arrived short {bad} times "
                                       f"({len(data)} of {expect[0]} bytes)")  # type: ignore[index]
                    raise _Refused("hash_mismatch", f"chunk {chunk} of {run.name} failed its sha256 {bad} times")
            spent.add(tr.name)
            self._failed_at[tr.name] = self.clock()

    def _chunk(self, run: _Run, part: _Partial, k: int) -> None:
        ix = part.index
        offset, size = _chunk_span(ix, k)
        data, tr = self._get(run, f"{run.name}/chunk/{k}", k, (size, ix["chunk_sha256"][k]),
                             frame=(ix["chunk_count"], ix["chunk_size"]))
        part.chunks[k] = data
        self._save_chunk(run, offset, data)
        res = run.result
        res.chunks_per_transport[tr] = res.chunks_per_transport.get(tr, 0) + 1
        res.t_last_byte_ns = self.clock()

    # ------------------------------------------------------------------ selection

    def select(self, name: str | None = None, *, time_of_day: str | None = None,
               weather: str | None = None) -> Selection:
        """The selection step of a TUF download, before the image is asked for: refresh the metadata
        (python-tuf, as ``download`` does) and choose the target from the signed targets' custom
        metadata: the one for this downloader's ``route`` (``choose_target``), or ``name`` when the
        scenario names the agent; then the checks ``download`` makes before any chunk (route,
        version, custom metadata). Why: the signed metadata is what says which agent is offered for
        the CAV's route, so no unsigned answer (the RSU's ``select?`` query) is needed; and the
        refresh's CPU (~5 ms of python-tuf) stays out of the download's latency. The next
        ``download`` of the chosen name uses this verified target without a second refresh.
        Never raises for bad metadata, names or links: the reason is in the ``Selection``."""
        t0 = self.clock()
        sel = Selection(name=None, reason=None, t_start_ns=t0)
        self._generation += 1
        self._selected.clear()
        self._failed_at = {t.name: None for t in self.transports}  # as each download call starts
        res = DownloadResult(name=name or "", ok=False, reason=None, t_request_ns=t0, t_first_request_ns=t0)
        try:
            if self.tuf is None:
                raise UserError("Downloader.select: only with a TufRoot (TUF metadata names the targets)")
            if name is not None and (not isinstance(name, str) or not NAME_RE.fullmatch(name)):
                raise _Refused("bad_name", f"bundle name {repr(name)[:60]} is not [A-Za-z0-9][A-Za-z0-9._-]* of at "
                               f"most {MAX_NAME} characters")
            run = _Run(name=name or "", result=res, started_ns=t0)
            updater = self._refresh(run, TufFetcher(self, run), prefetch_chunk=False)
            if name is None:
                # python-tuf exposes one target at a time (get_targetinfo); the verified targets role
                # is its trusted set's (tuf 7: ``_trusted_set.targets``), here to list what is offered
                targets = updater._trusted_set.targets.targets  # noqa: SLF001
                offered = {}
                for path, info in targets.items():
                    n = path[: -len("/image")] if path.endswith("/image") else None
                    custom = custom_of(info) if n and NAME_RE.fullmatch(n) else None
                    if isinstance(custom, Mapping):
                        offered[n] = custom
                if self.route is None:
                    raise UserError("Downloader.select: a route is needed to choose a target")
                name = choose_target(offered, self.route, time_of_day, weather, self.traffic_side)
                if name is None:
                    sel.reason = NO_AGENT
                    sel.detail = (f"the signed targets offer no agent for {self.route[0]} {self.route[1]} "
                                  f"({len(offered)} target(s))")
            if name is not None:
                info = updater.get_targetinfo(target_path(name))
                self._check_target(name, info)
                sel.name = name
                self._selected[name] = (info, self._generation)
        except _Refused as e:
            sel.reason, sel.detail, sel.refused = e.reason, e.detail, True
            log.warning("agent selection refused: %s: %s", e.reason, e.detail)
        except (_Stopped, _Incomplete) as e:
            sel.reason, sel.detail = e.reason, e.detail
            log.warning("agent selection %s: %s", e.reason, e.detail)
        except Exception as e:  # noqa: BLE001 - a bug must end in a row, not kill the CAV's download thread
            sel.reason, sel.detail = INTERNAL, f"{type(e).__name__}: {e}"
            log.exception("agent selection failed inside the downloader")
        sel.t_done_ns = self.clock()
        sel.bytes_total, sel.chunk_log = res.bytes_total, res.chunk_log
        return sel

    # ------------------------------------------------------------------ download

    def download(self, name: str) -> DownloadResult:
        """Download, verify and load bundle ``name`` (see the module doc); never raises for a bad bundle,
        name or link: every outcome is a ``DownloadResult`` with its reason."""
        t_request = self.clock()
        res = DownloadResult(name=name if isinstance(name, str) else repr(name)[:MAX_NAME], ok=False, reason=None,
                             t_request_ns=t_request, t_first_request_ns=t_request)
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            shown = repr(name)[:60] + ("..." if len(repr(name)) > 60 else "")
            res.name = name[:MAX_NAME] if isinstance(name, str) else res.name
            res.reason, res.refused = "bad_name", True
            res.detail = (f"bundle name {shown} ({len(name) if isinstance(name, str) else '?'} characters) is not "
                          f"[A-Za-z0-9][A-Za-z0-9._-]* of at most {MAX_NAME} characters")
            log.warning("agent download refused: %s", res.detail)
            return res
        self._failed_at = {t.name: None for t in self.transports}  # each call starts with every link in good standing
        run = _Run(name=name, result=res, started_ns=self._started.setdefault(name, t_request))
        try:
            if self.tuf is not None:
                self._download_tuf(run)
            else:
                self._download_signed(run)
        except _Refused as e:
            res.ok, res.reason, res.detail, res.refused = False, e.reason, e.detail, True
            self.forget(name)
            self._started.pop(name, None)
            log.warning("agent download %s refused: %s: %s", name, e.reason, e.detail)
        except _Stopped as e:
            res.ok, res.reason, res.detail, res.stopped = False, e.reason, e.detail, True
            self._started.pop(name, None)
            log.warning("agent download %s stopped: %s: %s", name, e.reason, e.detail)
        except _Incomplete as e:
            res.ok, res.reason, res.detail, res.resumable = False, e.reason, e.detail, True
            log.warning("agent download %s %s: %s (%d chunk(s) held)", name, e.reason, e.detail,
                        len(self._partials[name].chunks) if name in self._partials else 0)
        except Exception as e:  # noqa: BLE001 - a bug must end in a row, not kill the CAV's download thread
            res.ok, res.reason, res.detail = False, INTERNAL, f"{type(e).__name__}: {e}"
            self._started.pop(name, None)
            log.exception("agent download %s failed inside the downloader", name)
        finally:
            if run.image_fd is not None:
                os.close(run.image_fd)
                run.image_fd = None
        if res.ok:
            self._started.pop(name, None)
        res.refetched_chunks = sum(1 for k, n in run.requested.items() if k >= 0 and n > 1)
        return res

    def _tell_chunk_count(self, name: str, count: int) -> None:
        for t in self.transports:  # a pipelining transport asks for no chunk past the last
            tell = getattr(t, "chunk_count", None)
            if tell is not None:
                tell(name, count)

    def _partial_for(self, run: _Run, ix: dict[str, Any], index_bytes: bytes) -> _Partial:
        """The partial of this download: the held one when its index is ``ix``, else a fresh one."""
        name, res = run.name, run.result
        part = self._partials.get(name) or self._load_partial(name)
        if part is not None and part.index != ix:
            log.info("agent download %s: the index changed since the partial download; starting over", name)
            self.forget(name)
            part = None
        if part is None:
            part = _Partial(ix, index_bytes, {}, res.t_request_ns)
            self._partials[name] = part
            self._save_index(name, part)
        res.t_first_request_ns = part.t_first_request_ns
        res.chunks_resumed = len(part.chunks)
        return part

    # ------------------------------------------------------------------ TUF

    def _installed_path(self) -> Path:
        return self.state_dir / "installed.json"

    def _installed(self) -> dict[str, int]:
        try:
            data = json.loads(self._installed_path().read_text())
            return {str(k): int(v) for k, v in data.items()} if isinstance(data, dict) else {}
        except (OSError, ValueError, TypeError):
            return {}

    def _refresh(self, run: _Run, fetcher: TufFetcher, *, prefetch_chunk: bool) -> Updater:
        """python-tuf's metadata refresh over ``fetcher`` (root, timestamp, snapshot, targets: each
        verified and persisted in ``state_dir``); its refusals mapped to ours."""
        assert self.tuf is not None
        if isinstance(self._root, _Refused):
            raise self._root
        # first: the CPU work below overlaps the round trip
        self._prefetch_tuf(run, int(self._root or 1), chunk=prefetch_chunk)
        meta_dir = self.state_dir / "metadata"
        meta_dir.mkdir(parents=True, exist_ok=True)
        config = UpdaterConfig(root_max_length=METADATA_CAPS["root"], timestamp_max_length=METADATA_CAPS["timestamp"],
                               snapshot_max_length=METADATA_CAPS["snapshot"],
                               targets_max_length=METADATA_CAPS["targets"], prefix_targets_with_hash=False)
        try:
            updater = Updater(str(meta_dir), METADATA_BASE, target_base_url=TARGET_BASE, fetcher=fetcher,
                              config=config, bootstrap=self.tuf.root)
            updater.refresh()
        except _Ended:
            raise
        except Exception as e:  # noqa: BLE001 - python-tuf's verdicts, mapped; anything else is a bug
            mapped = _tuf_refusal(e)
            if mapped is None:
                raise
            raise mapped from None
        finally:
            for t in self.transports:  # metadata queries sent ahead and not needed (a cached snapshot)
                drop = getattr(t, "discard", None)
                if drop is not None:
                    drop(METADATA_BASE)
        return updater

    def _check_target(self, name: str, info: Any) -> tuple[dict[str, Any], bytes, int]:
        """The signed target of ``name`` (python-tuf's ``TargetFile``, verified by the refresh) checked
        before any chunk: its custom metadata (the transfer index), the CAV's route, the version
        against the installed one. Returns (index, its bytes, agent version); ``_Refused`` otherwise."""
        if info is None:
            raise _Refused("unknown_target", f"the signed targets list no {target_path(name)}")
        custom = custom_of(info)
        if custom is None:
            raise _Refused("metadata_invalid", f"target {info.path} carries no custom['ldt'] metadata")
        index_bytes = json.dumps(custom, sort_keys=True, separators=(",", ":")).encode()
        ix = _parse_index(name, index_bytes, self.max_bundle_bytes)
        if ix["total_bytes"] != info.length or ix["image_sha256"] != info.hashes.get("sha256"):
            raise _Refused("metadata_invalid", f"target {info.path}: custom metadata disagrees with its length/hash")
        if self.route is not None:
            got = (normalize_intersection(ix.get("intersection")), str(ix.get("direction") or "").strip().lower())
            approach = self.route[2] if len(self.route) > 2 else None
            problem = route_problem(ix, self.route[1], approach, self.route[0])
            if got[0] != self.route[0] or problem is not None:
                drives = f"{self.route[0]} {self.route[1]}" + (f" from {approach}" if approach else "")
                raise _Refused("wrong_target", f"{name} is signed for {got[0]} {got[1]}"
                               + (f" from {ix['approach']}" if ix.get("approach") else "")
                               + f", this CAV drives {drives}")
        if self.traffic_side is not None:
            problem = traffic_side_problem(ix, self.traffic_side)
            if problem is not None:
                raise _Refused("wrong_target", f"{name} {problem}")
        version = ix.get("agent_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise _Refused("metadata_invalid", f"target {info.path}: agent_version {version!r}")
        installed = self._installed().get(name)
        if installed is not None and version < installed:
            raise _Refused("rollback", f"{name} version {version} is older than the installed version {installed}")
        return ix, index_bytes, version

    def _download_tuf(self, run: _Run) -> None:
        name, res = run.name, run.result
        assert self.tuf is not None
        fetcher = TufFetcher(self, run)
        held = self._selected.pop(name, None)
        if held is not None and held[1] == self._generation:
            # the selection step verified the metadata just before this call: straight to the image
            info = held[0]
            self._prefetch_image(run)
        else:
            info = self._refresh(run, fetcher, prefetch_chunk=True).get_targetinfo(target_path(name))
        res.t_index_ns = self.clock()
        ix, index_bytes, version = self._check_target(name, info)
        res.chunk_count, res.image_bytes = ix["chunk_count"], ix["total_bytes"]
        self._tell_chunk_count(name, ix["chunk_count"])
        part = self._partial_for(run, ix, index_bytes)
        fetcher.part = part
        try:
            # what Updater.download_target does (python-tuf's length cap while reading, then the target's
            # length and hashes), without its round trip through two files: the image stays in memory
            image = fetcher.download_bytes(TARGET_BASE + info.path, info.length)
            info.verify_length_and_hashes(image)
        except _Ended:
            raise
        except Exception as e:  # noqa: BLE001
            mapped = _tuf_refusal(e)
            if mapped is None:
                raise
            raise mapped from None
        if res.t_last_byte_ns is None:
            res.t_last_byte_ns = self.clock()
        blobs = {f["name"]: image[f["offset"]: f["offset"] + f["bytes"]] for f in ix["files"]}
        try:
            manifest = read_manifest(Path(name), blobs[MANIFEST])
        except BundleError as e:
            raise _Refused("load_failed", f"manifest refused: {e.detail}") from None
        self._check_index(name, ix, manifest)
        self._finish(run, manifest, blobs)
        inst = self._installed()
        inst[name] = max(version, inst.get(name, 0))
        self.state_dir.mkdir(parents=True, exist_ok=True)
        tmp_path = self._installed_path().with_suffix(".tmp")
        tmp_path.write_text(json.dumps(inst, sort_keys=True))
        tmp_path.replace(self._installed_path())

    def _prefetch_tuf(self, run: _Run, version: int, chunk: bool = True) -> None:
        """Let the first transport send the four metadata queries (and, with ``chunk`` on a fresh
        download, chunk 0 and the ones after it) in one round trip (``ZenohTransport.prefetch``);
        ``version``: the bootstrap root's (python-tuf asks for the next one first). Nothing is trusted
        earlier for it: python-tuf verifies the metadata, each chunk is checked against its signed hash."""
        now = self.clock()
        first = next((t for t in self.transports if self._eligible(t.name, now)), None)
        prefetch = getattr(first, "prefetch", None)
        if prefetch is None:
            return
        timeout = _expected_timeout(self.chunk_timeout_s, first.name)
        for f in (f"{version + 1}.root.json", "timestamp.json", "snapshot.json", "targets.json"):
            prefetch(METADATA_BASE + f, timeout)
        if chunk:
            self._prefetch_image(run)

    def _prefetch_image(self, run: _Run) -> None:
        """On a fresh download, let the first transport send chunk 0 (and the ones after it) now."""
        if run.name in self._partials or self._partial_on_disk(run.name):
            return
        now = self.clock()
        first = next((t for t in self.transports if self._eligible(t.name, now)), None)
        prefetch = getattr(first, "prefetch", None)
        if prefetch is not None:
            prefetch(f"{run.name}/chunk/0", _expected_timeout(self.chunk_timeout_s, first.name))

    # ------------------------------------------------------------------ the Ed25519 path

    def _download_signed(self, run: _Run) -> None:
        name, res = run.name, run.result
        self._prefetch_head(run)
        index_bytes, _ = self._get(run, f"{name}/index", -1, None, cap=MAX_INDEX_BYTES)
        res.t_index_ns = self.clock()
        ix = _parse_index(name, index_bytes, self.max_bundle_bytes)
        res.chunk_count, res.image_bytes = ix["chunk_count"], ix["total_bytes"]
        self._tell_chunk_count(name, ix["chunk_count"])
        files = {f["name"]: f for f in ix["files"]}
        if SIGNATURE not in files or not ix.get("signed", True):
            raise _Refused("unsigned", f"the index of {name} lists no {SIGNATURE}: the bundle is not signed")
        part = self._partial_for(run, ix, index_bytes)

        # head: manifest + signature, verified before anything else is fetched
        size = ix["chunk_size"]
        head_end = files[SIGNATURE]["offset"] + files[SIGNATURE]["bytes"]
        head = range(0, math.ceil(head_end / size))
        for k in head:
            if k not in part.chunks:
                self._chunk(run, part, k)
        head_bytes = b"".join(part.chunks[k] for k in head)
        manifest_bytes = head_bytes[: files[MANIFEST]["bytes"]]
        sig_bytes = head_bytes[files[SIGNATURE]["offset"]: head_end]
        try:
            res.key_id = verify_manifest_signature(manifest_bytes, sig_bytes, self.trusted_key)  # type: ignore[arg-type]
        except SignatureError as e:
            raise _Refused(_SIG_REASON[e.reason], e.detail) from None
        try:
            manifest = read_manifest(Path(name), manifest_bytes)
        except BundleError as e:
            raise _Refused("load_failed", f"signed manifest refused: {e.detail}") from None
        self._check_index(name, ix, manifest)

        # the rest, in order
        for k in range(ix["chunk_count"]):
            if k not in part.chunks:
                self._chunk(run, part, k)
        if res.t_last_byte_ns is None:
            res.t_last_byte_ns = self.clock()
        image = b"".join(part.chunks[k] for k in range(ix["chunk_count"]))
        if hashlib.sha256(image).hexdigest() != ix["image_sha256"]:
            raise _Refused("hash_mismatch", f"the image of {name} does not match the index's image_sha256")
        blobs = {f["name"]: image[f["offset"]: f["offset"] + f["bytes"]] for f in ix["files"]}
        self._finish(run, manifest, blobs)

    def _finish(self, run: _Run, manifest: dict[str, Any], blobs: dict[str, bytes]) -> None:
        """Every file against the manifest, then install and load."""
        name, res = run.name, run.result
        for n in manifest["files"]:
            try:
                verify_bytes(manifest, n, blobs[n])
            except BundleError as e:
                raise _Refused("hash_mismatch", f"{n}: {e.detail}") from None
        agent = self._install(name, blobs)
        res.t_loaded_ns = self.clock()
        res.ok, res.agent, res.path = True, agent, agent.path
        self.forget(name)
        log.info("agent download %s: loaded, %d bytes, %.1f ms to the last byte, %.1f ms to loaded", name,
                 res.image_bytes or 0, res.latency_to_last_byte_ms or 0.0, res.latency_to_loaded_ms or 0.0)

    def _prefetch_head(self, run: _Run) -> None:
        """On a fresh download, let the transport the index will come from send the index query
        and the first chunks' right away (``ZenohTransport.prefetch``); a resumed one holds chunks
        already. Nothing is trusted earlier for it: each chunk is checked against the signed index."""
        if run.name in self._partials or self._partial_on_disk(run.name):
            return
        now = self.clock()
        first = next((t for t in self.transports if self._eligible(t.name, now)), None)
        prefetch = getattr(first, "prefetch", None)
        if prefetch is not None:
            timeout = _expected_timeout(self.chunk_timeout_s, first.name)
            prefetch(f"{run.name}/index", timeout)
            prefetch(f"{run.name}/chunk/0", timeout)

    def _check_index(self, name: str, ix: dict[str, Any], manifest: dict[str, Any]) -> None:
        """The index (unsigned on the Ed25519 path, signed with TUF) against the manifest it carries."""
        sig = [SIGNATURE] if any(f["name"] == SIGNATURE for f in ix["files"]) or self.tuf is None else []
        want = image_order([MANIFEST, *sig, *manifest["files"]])
        got = [f["name"] for f in ix["files"]]
        sizes = {f["name"]: f["bytes"] for f in ix["files"]}
        want_total = (sizes[MANIFEST] + sizes.get(SIGNATURE, 0)
                      + sum(int(e["bytes"]) for e in manifest["files"].values()))
        short = [n for n in manifest["files"] if sizes.get(n, 0) < manifest["files"][n]["bytes"]]
        if ix["total_bytes"] < want_total and short:
            raise _Refused("truncated", f"the index of {name} holds {ix['total_bytes']} bytes, the signed manifest "
                           f"needs {want_total} ({', '.join(short)} short)")
        if got != want:
            raise _Refused("index_inconsistent", f"the index of {name} lists files {got}, the signed manifest {want}")
        for n in manifest["files"]:
            if sizes[n] != manifest["files"][n]["bytes"]:
                raise _Refused("index_inconsistent", f"the index of {name} gives {n} {sizes[n]} bytes, the signed "
                               f"manifest {manifest['files'][n]['bytes']}")
        for key in ("intersection", "direction", "approach", "traffic_side", "manifest_sha256"):
            if key == "traffic_side" and key not in ix:
                continue  # an index of before the key: the side, when the CAV checks one, was checked signed
            a, b = ix.get(key), manifest.get(key)
            if key == "intersection":
                a, b = normalize_intersection(a), normalize_intersection(b)
            elif key == "direction":
                a, b = str(a or "").strip().lower(), str(b or "").strip().lower()
            if a != b:
                raise _Refused("index_inconsistent", f"the index of {name} says {key} {ix.get(key)!r}, the signed "
                               f"manifest {manifest.get(key)!r}")

    def _install(self, name: str, blobs: dict[str, bytes]) -> LoadedAgent:
        """Write the verified files to a hidden folder, load them there, then rename into ``out_dir/<name>``."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        final = self.out_dir / name
        tmp = self.out_dir / f".{name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            for n, data in blobs.items():
                (tmp / n).write_bytes(data)
            try:
                agent = load_bundle(tmp)
            except BundleError as e:
                raise _Refused("load_failed", f"{e.file}: {e.detail}") from None
            old = None
            if final.exists():
                old = self.out_dir / f".{name}.old-{os.getpid()}"
                shutil.rmtree(old, ignore_errors=True)
                os.replace(final, old)
            os.replace(tmp, final)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        agent.path = final
        return agent


def warm_up() -> float:
    """Run the TUF path once against a throwaway repository in memory (no target, no link, no file
    outside a temporary folder); returns the milliseconds it took.

    Why: the first metadata refresh of a process pays one-time costs (python-tuf's and
    securesystemslib's lazy imports and first parses, ~10 ms on a small host), which otherwise land
    inside the CAV's first download; ``CavNode`` calls this at start, off the download path."""
    import tempfile

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from testbed.bundles.tuf_repo import TufKeys, make_metadata

    t0 = time.perf_counter()
    op = Ed25519PrivateKey.generate()
    files = make_metadata(TufKeys.generate(op), {})

    class _Local:
        name = "warm-up"

        def fetch(self, key: str, timeout_s: float, max_bytes: int | None = None) -> bytes:
            data = files.get(key[len(METADATA_BASE):]) if key.startswith(METADATA_BASE) else None
            if data is None:
                raise TransportError(f"no {key}", kind="remote")
            return data

    with tempfile.TemporaryDirectory(prefix="ldt-tuf-warm-") as d:
        dl = Downloader([_Local()], TufRoot(files["root.json"], (op.public_key(),)), out_dir=d)
        res = DownloadResult(name="warm-up", ok=False, reason=None)
        try:
            dl._download_tuf(_Run(name="warm-up", result=res, started_ns=dl.clock()))
        except _Refused as e:  # no target in it: the refusal is the expected end
            if e.reason != "unknown_target":
                raise RuntimeError(f"TUF warm-up: {e}") from None
    return (time.perf_counter() - t0) * 1e3

