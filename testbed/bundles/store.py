"""The RSU's agent store: verified bundles cut into chunks, answered by path, transport-agnostic.

Who does what: ``AgentStore(directory)`` loads every bundle folder under
``directory`` (each checked with ``check_bundle``, without torch; a bad one is skipped and
its reason logged and kept in ``skipped``); ``select`` picks the bundle the
cloud says a CAV will need; ``prefetch`` builds transfer images before the
CAV arrives; ``answer(path)`` returns the bytes of ``"<name>/index"`` or
``"<name>/chunk/<k>"`` (the zenoh queryable of the RSU process prefixes and
strips its own key expression around it); ``stats`` says what was served.

Transfer image: the bytes of the bundle's files in a fixed order,
``manifest.json`` first, then ``manifest.sig`` (when signed), then the other
files sorted by name, concatenated and cut into ``chunk_size`` pieces (the
last one shorter). The manifest and its signature come first so that a CAV
can check the signature from the first chunk(s) and refuse a bundle before it
fetches the weights. The transfer index (``"<name>/index"``, JSON) says how
to cut the image back into files and how to check each piece::

    {"format": "ldt-agent-transfer-index", "version": 1, "name": ...,
     "files": [{"name": "manifest.json", "offset": 0, "bytes": ...}, ...],
     "signed": true, "key_id": "<signing key id or null>",
     "total_bytes": ..., "chunk_size": ..., "chunk_count": ...,
     "chunk_sha256": ["<hex>", ...], "image_sha256": "<hex>",
     "manifest_sha256": "<the manifest's own manifest_sha256>",
     "intersection": ..., "direction": ..., "traffic_side": ..., "conditions": {...}}

The index is transport metadata, not trusted: the CAV checks it against the
signed manifest (file list, sizes, intersection, direction, traffic side) once it holds the
manifest, and every file against the manifest's sha256 at the end.

Chunk replies (``"<name>/chunk/<k>"``) are self-describing: a 32-byte little-endian header
(``CHUNK_HEADER``, magic ``LDCK``) in front of the chunk's bytes, so that a capture of an open bus
(``security.bus: open``) shows which chunk of which bundle each reply carries (``tools/ldt_chunk.lua``)::

    offset  bytes  field
    0       4      magic "LDCK"
    4       1      version (1)
    5       1      flags (0; reserved)
    6       2      header bytes (32)
    8       4      chunk index k (0-based)
    12      4      chunk count of the bundle
    16      4      payload bytes that follow (the chunk's own length)
    20      4      the bundle's chunk size (k * chunk size: the chunk's offset in the image)
    24      8      the first 8 bytes of sha256(bundle name)

The header is transport framing, not trusted: the receiver (``unframe_chunk``, called by the
downloader) checks every field against what it asked for and what the index says, and strips it;
the index's ``chunk_sha256``, the TUF target's hash and the per-chunk hashes in its custom metadata
all stay over the chunk's own bytes (``image``, ``index``). 32 bytes per 256 KiB chunk is 0.012 %
of the bytes on the wire. The index and the ``tuf/`` replies carry no header (JSON, readable as is).

Chunk size: 256 KiB by default (``DEFAULT_CHUNK_SIZE``). The shipped #1 bundle
(2.49 MB) is 10 chunks, a paper-sized one (11-13 MB) about 50, so the index
stays small (64 hex digits a chunk). It is the unit of resumption: an outage
costs at most the chunk in flight, 2 ms of mmWave at 1 Gbit/s or ~100 ms of
a 20 Mbit/s cellular link, and a per-chunk timeout stays short on every link.
Larger chunks amortise the per-request round trip better (a one-at-a-time
fetch over a 1 ms RTT mmWave hop spends ~1/3 of the time waiting at 256 KiB);
the downloader's rate figure shows it, and the zenoh layer may pipeline.

Bundle names are their folder names (the manifest's ``name`` field is
informative); a name must match ``[A-Za-z0-9][A-Za-z0-9._-]{0,99}`` (at most
``MAX_NAME`` characters, no ``/``, not starting with a dot, so no ``..``) so
that it is a safe zenoh key chunk and file name. Hidden folders (``.x``, e.g.
the temporary folders ``save_bundle`` renames into place) are ignored.

TUF metadata: the folder ``tuf/`` of a store (``TUF_DIR``; written by
``testbed.bundles.tuf_repo.publish_store``) is no bundle; its files
(``root.json``, ``<n>.root.json``, ``timestamp.json``, ``snapshot.json``,
``targets.json``) are answered as ``"tuf/<file>"``, read from disk at each
request (a few kB; a republished repository is served at once), at most
``MAX_METADATA_BYTES``. The CAV trusts nothing of them before python-tuf
verified them against its trusted root.

Thread-safe: a zenoh queryable answers from its own threads.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from testbed.bundles.manifest import (
    MANIFEST,
    SIGNATURE,
    BundleError,
    check_bundle,
    route_problem,
    verify_bytes,
)
from testbed.errors import UserError

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "INDEX_FORMAT",
    "INDEX_VERSION",
    "NAME_RE",
    "MAX_NAME",
    "TUF_DIR",
    "METADATA_RE",
    "MAX_METADATA_BYTES",
    "StoreError",
    "ChunkHeaderError",
    "AgentStore",
    "CHUNK_MAGIC",
    "CHUNK_HEADER_BYTES",
    "frame_chunk",
    "unframe_chunk",
    "name_hash",
    "image_order",
    "normalize_intersection",
]

log = logging.getLogger(__name__)

#: bytes per chunk (256 KiB): see the module doc for why
DEFAULT_CHUNK_SIZE = 256 * 1024
MIN_CHUNK_SIZE = 1024
MAX_CHUNK_SIZE = 64 * 1024 * 1024
INDEX_FORMAT = "ldt-agent-transfer-index"
INDEX_VERSION = 1
#: the longest bundle name (a zenoh key chunk, a file name)
MAX_NAME = 100
NAME_RE = re.compile(rf"[A-Za-z0-9][A-Za-z0-9._-]{{0,{MAX_NAME - 1}}}")
#: the store's folder of TUF metadata (never a bundle)
TUF_DIR = "tuf"
#: the metadata files a store answers under ``tuf/``
METADATA_RE = re.compile(r"(?:[1-9][0-9]{0,9}\.)?(?:root|timestamp|snapshot|targets)\.json")
#: a metadata file larger than this is not served (targets.json of 50 bundles of 50 chunks: ~200 kB)
MAX_METADATA_BYTES = 4 * 1024 * 1024
_CHUNK_RE = re.compile(r"0|[1-9][0-9]{0,9}")
#: the chunk reply's header (see the module doc): magic, version, flags, header bytes, index, count,
#: payload bytes, chunk size, name hash; little-endian
CHUNK_HEADER = struct.Struct("<4sBBHIIII8s")
CHUNK_MAGIC = b"LDCK"
CHUNK_VERSION = 1
CHUNK_HEADER_BYTES = CHUNK_HEADER.size
assert CHUNK_HEADER_BYTES == 32


class StoreError(UserError):
    """A request the store cannot answer: unknown bundle, chunk out of range, bad path."""


class ChunkHeaderError(ValueError):
    """A chunk reply whose header is not the one asked for (``unframe_chunk``); the message names the field."""


def name_hash(name: str) -> bytes:
    """The 8 bytes of a chunk header that name its bundle: the head of sha256(name)."""
    return hashlib.sha256(name.encode()).digest()[:8]


def frame_chunk(name: str, k: int, count: int, chunk_size: int, data: bytes) -> bytes:
    """Chunk ``k`` of ``count`` of bundle ``name`` as the store sends it: its header, then ``data``."""
    return CHUNK_HEADER.pack(CHUNK_MAGIC, CHUNK_VERSION, 0, CHUNK_HEADER_BYTES, k, count, len(data), chunk_size,
                             name_hash(name)) + data


def unframe_chunk(reply: bytes, name: str, k: int, count: int, chunk_size: int, size: int) -> bytes:
    """The chunk bytes of ``reply``, once its header says it is chunk ``k`` of ``count`` of bundle ``name``
    (cut at ``chunk_size``) and declares ``size`` payload bytes; ``ChunkHeaderError`` otherwise. A payload
    shorter than declared is returned as it is (the caller's size check calls it short, as a truncated
    chunk); one longer than declared is refused here."""
    if len(reply) < CHUNK_HEADER_BYTES:
        raise ChunkHeaderError(f"{len(reply)} B, shorter than the {CHUNK_HEADER_BYTES}-byte chunk header")
    magic, version, flags, hbytes, got_k, got_count, length, got_cs, got_name = CHUNK_HEADER.unpack_from(reply)
    want = (("magic", magic, CHUNK_MAGIC), ("version", version, CHUNK_VERSION), ("flags", flags, 0),
            ("header bytes", hbytes, CHUNK_HEADER_BYTES), ("chunk index", got_k, k),
            ("chunk count", got_count, count), ("payload bytes", length, size), ("chunk size", got_cs, chunk_size),
            ("bundle name hash", got_name, name_hash(name)))
    for field_name, got, expected in want:
        if got != expected:
            raise ChunkHeaderError(f"chunk header's {field_name} is {got!r}, expected {expected!r}")
    payload = reply[CHUNK_HEADER_BYTES:]
    if len(payload) > length:
        raise ChunkHeaderError(f"{len(payload)} payload bytes after a header that declares {length}")
    return payload


def image_order(names: Iterable[str]) -> list[str]:
    """The order of files in a transfer image: manifest.json, manifest.sig, then the rest sorted."""
    names = set(names)
    head = [n for n in (MANIFEST, SIGNATURE) if n in names]
    return head + sorted(names - {MANIFEST, SIGNATURE})


def normalize_intersection(value: Any) -> str | None:
    """An intersection id for comparison: ``1``, ``"1"`` and ``"Intersection-1"`` all become ``"intersection-1"``."""
    if value is None:
        return None
    s = str(value).strip().lower()
    return f"intersection-{int(s)}" if s.isdigit() else s


def _tags(value: Any) -> set[str] | None:
    """A manifest condition's value as a set of lowercase tags (a string or a list of them); None if absent."""
    if value is None:
        return None
    if isinstance(value, (list, tuple, set)):
        return {str(v).strip().lower() for v in value}
    return {str(value).strip().lower()}


def choose_target(candidates: Mapping[str, Mapping[str, Any]], route: tuple[Any, str],
                  time_of_day: str | None = None, weather: str | None = None,
                  traffic_side: str | None = None) -> str | None:
    """The bundle for ``route`` (intersection, direction[, approach]) among ``candidates`` (name -> its manifest,
    or the signed custom metadata of its TUF target: the same keys), by one rule for the RSU's store
    (``AgentStore.select``) and the CAV's choice from signed metadata (``download.Downloader.select``).

    The route must be equal (intersection by ``normalize_intersection``). A requested condition
    (``time_of_day``, ``weather``; None = unknown) matches when the candidate's ``conditions`` has no
    such key (a general agent) or lists the value (a string or a list of strings, case-insensitive).
    Among matches the most specific wins: most requested conditions named explicitly, then fewest
    condition keys the request left unknown (no rain agent when the weather is unknown if a general
    one exists), then the name. With ``traffic_side`` (the CAV's world's side) an agent of that
    side comes before every other (a wrong-side one is still chosen when it is all there is: the
    downloader then refuses it, so the attempt shows as a refusal, not as "no agent"). With an
    approach in ``route``, an agent trained for another approach is not for the route
    (``manifest.route_problem``) and one trained for this approach comes before one naming none.
    None when nothing is for the route."""
    want_i, want_d = normalize_intersection(route[0]), str(route[1]).strip().lower()
    want_a = route[2] if len(route) > 2 else None
    request = {"time_of_day": time_of_day, "weather": weather}
    ranked = []
    for name, meta in candidates.items():
        if normalize_intersection(meta.get("intersection")) != want_i \
                or route_problem(meta, want_d, want_a, want_i) is not None:
            continue
        conds = meta.get("conditions") or {}
        if not isinstance(conds, Mapping):
            continue
        explicit, ok = 0, True
        for key, value in request.items():
            if value is None:
                continue
            tags = _tags(conds.get(key))
            if tags is None:
                continue
            if str(value).strip().lower() not in tags:
                ok = False
                break
            explicit += 1
        if ok:
            other_side = traffic_side is not None and meta.get("traffic_side") != traffic_side
            general = want_a is not None and meta.get("approach") is None
            ranked.append((other_side, general, -explicit, sum(1 for key in conds if request.get(key) is None),
                           name))
    return min(ranked)[-1] if ranked else None


@dataclass
class _Entry:
    name: str
    path: Path
    manifest: dict[str, Any]
    signed: bool
    loaded_ns: int
    chunks: list[bytes] | None = None  # the transfer image, cut once (a reply copies nothing more)
    image_bytes: int = 0
    index_bytes: bytes | None = None
    prepared_ns: int | None = None
    prepared_by: str | None = None
    index_requests: int = 0
    chunk_requests: dict[int, int] = field(default_factory=dict)
    bytes_served: int = 0


class AgentStore:
    """Every valid bundle under ``directory``, answered as an index and chunks (see the module doc).

    ``chunk_size``: bytes per chunk, 1 KiB to 64 MiB (default 256 KiB).
    ``clock``: nanoseconds, for the prepared-at stamps (default ``time.time_ns``).
    """

    def __init__(self, directory: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.directory = Path(directory)
        if not isinstance(chunk_size, int) or not MIN_CHUNK_SIZE <= chunk_size <= MAX_CHUNK_SIZE:
            raise UserError(f"AgentStore: chunk_size {chunk_size!r}; "
                            f"allowed: an integer {MIN_CHUNK_SIZE}..{MAX_CHUNK_SIZE} bytes")
        if not self.directory.is_dir():
            raise UserError(f"agent store {self.directory}: no such folder")
        self.chunk_size = chunk_size
        self._clock = clock
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        #: bundle folders that were not loaded, and why
        self.skipped: dict[str, str] = {}
        self._bad_requests = 0
        self._metadata_served = 0
        for p in sorted(self.directory.iterdir(), key=lambda q: q.name):
            if p.name.startswith(".") or not p.is_dir() or p.name == TUF_DIR:
                continue
            if not NAME_RE.fullmatch(p.name):
                self._skip(p.name,
                           f"name {p.name!r} is not [A-Za-z0-9][A-Za-z0-9._-]* of at most {MAX_NAME} characters")
                continue
            try:
                checked = check_bundle(p)
            except BundleError as e:
                self._skip(p.name, str(e))
                continue
            self._entries[p.name] = _Entry(name=p.name, path=p, manifest=checked.manifest,
                                           signed=checked.signed, loaded_ns=self._clock())
        log.info("agent store %s: %d bundle(s) %s, %d skipped", self.directory, len(self._entries),
                 sorted(self._entries), len(self.skipped))

    def _skip(self, name: str, reason: str) -> None:
        self.skipped[name] = reason
        log.warning("agent store %s: skipping %s: %s", self.directory, name, reason)

    # ------------------------------------------------------------------ lookup

    @property
    def names(self) -> list[str]:
        """The bundles this store serves, sorted."""
        return sorted(self._entries)

    def _entry(self, name: str) -> _Entry:
        e = self._entries.get(name)
        if e is None:
            serving = ", ".join(self.names) or "none"
            raise StoreError(f"agent store {self.directory}: no bundle {name!r} (serving: {serving})")
        return e

    def manifest(self, name: str) -> dict[str, Any]:
        """The verified manifest of bundle ``name``."""
        return self._entry(name).manifest

    def select(self, intersection: Any, direction: str, time_of_day: str | None = None,
               weather: str | None = None, traffic_side: str | None = None) -> str | None:
        """The bundle for a CAV that will take ``direction`` at ``intersection``, or None
        (the rule: ``choose_target``)."""
        return choose_target({name: e.manifest for name, e in self._entries.items()}, (intersection, direction),
                             time_of_day, weather, traffic_side)

    # ------------------------------------------------------------------ images

    def _build(self, e: _Entry, by: str) -> None:
        """Read the files once, check them against the verified manifest, cut the image; caller holds the lock."""
        if e.chunks is not None:
            return
        names = image_order([MANIFEST, *([SIGNATURE] if e.signed else []), *e.manifest["files"]])
        blobs = {}
        for n in names:
            p = e.path / n
            if p.is_symlink() or not p.is_file():
                raise StoreError(f"agent store: bundle {e.name}: {n} is missing or not a plain file "
                                 "since it was loaded")
            blobs[n] = p.read_bytes()
        try:
            on_disk = json.loads(blobs[MANIFEST])
        except ValueError:
            on_disk = None
        if on_disk != e.manifest:
            raise StoreError(f"agent store: bundle {e.name}: {MANIFEST} changed since it was loaded; reload the store")
        for n in e.manifest["files"]:
            try:
                verify_bytes(e.manifest, n, blobs[n])
            except BundleError as err:
                raise StoreError(
                    f"agent store: bundle {e.name}: {n} changed since it was loaded: {err.detail}") from None
        image = b"".join(blobs[n] for n in names)
        files, pos = [], 0
        for n in names:
            files.append({"name": n, "offset": pos, "bytes": len(blobs[n])})
            pos += len(blobs[n])
        count = max(1, math.ceil(len(image) / self.chunk_size))
        chunks = [image[k * self.chunk_size:(k + 1) * self.chunk_size] for k in range(count)]
        key = None
        if e.signed:
            try:
                key = json.loads(blobs[SIGNATURE]).get("key_id")
            except (ValueError, AttributeError):
                key = None  # the CAV will call it malformed
        index = {
            "format": INDEX_FORMAT,
            "version": INDEX_VERSION,
            "name": e.name,
            "files": files,
            "signed": e.signed,
            "key_id": key if isinstance(key, str) else None,
            "total_bytes": len(image),
            "chunk_size": self.chunk_size,
            "chunk_count": count,
            "chunk_sha256": [hashlib.sha256(c).hexdigest() for c in chunks],
            "image_sha256": hashlib.sha256(image).hexdigest(),
            "manifest_sha256": e.manifest.get("manifest_sha256"),
            "intersection": e.manifest.get("intersection"),
            "direction": e.manifest.get("direction"),
            "traffic_side": e.manifest.get("traffic_side"),
            "conditions": e.manifest.get("conditions") or {},
        }
        if e.manifest.get("approach") is not None:  # the route a CAV's approach is checked against (absent: any)
            index["approach"] = e.manifest.get("approach")
        e.chunks, e.image_bytes = chunks, len(image)
        e.index_bytes = json.dumps(index, sort_keys=True, separators=(",", ":")).encode()
        e.prepared_ns, e.prepared_by = self._clock(), by
        log.info("agent store: prepared %s (%s): %d bytes in %d chunk(s) of %d", e.name, by, len(image), count,
                 self.chunk_size)

    def prefetch(self, names: Iterable[str]) -> dict[str, int]:
        """Build the transfer images of ``names`` now (the cloud said a CAV is coming); name -> prepared-at ns.

        Already-built images keep their first stamp. ``StoreError`` for an unknown name.
        """
        out = {}
        for name in names:
            e = self._entry(name)
            with self._lock:
                self._build(e, "prefetch")
            out[name] = int(e.prepared_ns)  # type: ignore[arg-type]
        return out

    def prepared(self, name: str) -> tuple[int, str] | None:
        """(prepared-at ns, "prefetch" or "request") once the image of ``name`` is built, else None."""
        e = self._entry(name)
        return None if e.prepared_ns is None else (e.prepared_ns, str(e.prepared_by))

    def image(self, name: str) -> bytes:
        """The transfer image of ``name`` (every chunk joined; what a TUF target's length and hash cover)."""
        e = self._entry(name)
        with self._lock:
            self._build(e, "request")
            return b"".join(e.chunks or [])

    def index(self, name: str) -> dict[str, Any]:
        """The transfer index of ``name`` as a dict (builds the image on first use)."""
        e = self._entry(name)
        with self._lock:
            self._build(e, "request")
        return json.loads(e.index_bytes)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ serving

    def answer(self, path: str) -> bytes:
        """The reply to ``"<name>/index"``, ``"<name>/chunk/<k>"`` (k decimal, 0-based; the chunk behind its
        header, ``frame_chunk``) or ``"tuf/<file>"``; ``StoreError`` otherwise."""
        if not isinstance(path, str):
            raise StoreError(f"agent store: request path must be a string, got {type(path).__name__}")
        parts = path.split("/")
        try:
            if len(parts) == 2 and parts[0] == TUF_DIR:
                return self._metadata(parts[1])
            if len(parts) == 2 and parts[1] == "index":
                e = self._entry(parts[0])
                with self._lock:
                    self._build(e, "request")
                    e.index_requests += 1
                    data = e.index_bytes
                    e.bytes_served += len(data)  # type: ignore[arg-type]
                return data  # type: ignore[return-value]
            if len(parts) == 3 and parts[1] == "chunk":
                e = self._entry(parts[0])
                if not _CHUNK_RE.fullmatch(parts[2]):
                    raise StoreError(f"agent store: chunk number {parts[2]!r} in {path!r} is not a decimal integer")
                k = int(parts[2])
                with self._lock:
                    self._build(e, "request")
                    chunks = e.chunks or []
                    if k >= len(chunks):
                        raise StoreError(f"agent store: bundle {e.name} has chunks 0..{len(chunks) - 1}, not {k}")
                    raw, count = chunks[k], len(chunks)
                    e.chunk_requests[k] = e.chunk_requests.get(k, 0) + 1
                    e.bytes_served += CHUNK_HEADER_BYTES + len(raw)
                return frame_chunk(e.name, k, count, self.chunk_size, raw)  # one copy, outside the lock
            raise StoreError(f"agent store: bad request path {path!r}; expected '<name>/index' or '<name>/chunk/<k>'")
        except StoreError:
            with self._lock:
                self._bad_requests += 1
            raise

    def _metadata(self, file: str) -> bytes:
        """``tuf/<file>``: one TUF metadata file of this store, read now; ``StoreError`` if absent."""
        if not METADATA_RE.fullmatch(file):
            raise StoreError(f"agent store: {TUF_DIR}/{file[:80]!r} is no TUF metadata file")
        p = self.directory / TUF_DIR / file
        try:
            if p.is_symlink() or not p.is_file():
                raise StoreError(f"agent store {self.directory}: no {TUF_DIR}/{file}")
            if p.stat().st_size > MAX_METADATA_BYTES:
                raise StoreError(f"agent store {self.directory}: {TUF_DIR}/{file} is over {MAX_METADATA_BYTES} B")
            data = p.read_bytes()
        except OSError as e:
            raise StoreError(f"agent store {self.directory}: {TUF_DIR}/{file}: {e}") from None
        with self._lock:
            self._metadata_served += len(data)
        return data

    def stats(self) -> dict[str, Any]:
        """What was served: per bundle, index requests, chunks (total and per chunk), bytes; and bad requests."""
        with self._lock:
            bundles = {
                name: {
                    "index_requests": e.index_requests,
                    "chunks_served": sum(e.chunk_requests.values()),
                    "chunk_requests": dict(sorted(e.chunk_requests.items())),
                    "bytes_served": e.bytes_served,
                    "image_bytes": None if e.chunks is None else e.image_bytes,
                    "chunk_count": None if e.chunks is None else len(e.chunks),
                    "signed": e.signed,
                    "prepared_ns": e.prepared_ns,
                    "prepared_by": e.prepared_by,
                }
                for name, e in sorted(self._entries.items())
            }
            return {"bundles": bundles, "bad_requests": self._bad_requests, "skipped": dict(self.skipped),
                    "metadata_bytes_served": self._metadata_served,
                    "chunk_size": self.chunk_size}
