"""The agent bundle format and every check a bundle passes before it is used; no torch.

Who does what: ``check_bundle`` verifies a bundle folder and returns its
manifest and tensors as numpy arrays (``testbed.rl.bundle.load_bundle`` turns
them into a policy, the RSU's store serves the checked files);
``read_manifest`` checks a manifest's own bytes (a downloader holds them before
the weights); ``verify_bytes`` checks one file's bytes against a manifest;
``bundle_sha256_tree`` names a bundle by its content. Writing a bundle needs
the trained network, so ``save_bundle`` lives in ``testbed.rl.bundle``.

A bundle is a folder (``agents/<name>/``) holding exactly:

* ``actor.safetensors``: the actor's weights (``actor.<i>.weight`` shaped
  (in, out) so that a layer is ``x @ W + b``, ``actor.<i>.bias``) and the
  tensors that map physical units: ``norm.obs_mean``, ``norm.obs_std`` (std
  + eps), ``norm.act_low``, ``norm.act_high`` (the [-1, 1] action scaling);
* optionally ``critic.safetensors``: both critics (``critic.<i>.weight``
  (2, in, out), ``critic.<i>.bias`` (2, 1, out));
* optionally ``manifest.sig``: the operator's detached Ed25519 signature over
  the exact bytes of ``manifest.json`` (written by
  ``testbed.bundles.signing.sign_bundle``). It is the one file the manifest
  cannot list (it signs the manifest), so checking accepts it unlisted, as a
  plain file, without reading it: checking it needs the trusted public key,
  which is the caller's (``signing.verify_bundle_signature``; the CAV's
  downloader checks it before it fetches the weights). It is left out of
  ``bundle_sha256_tree``: the tree names the content, and signing (or
  re-signing with another key) does not change what the agent is;
* ``manifest.json``: format and version; intersection, direction (the
  movement), approach and route (the route its training evaluated and
  selected the seed on, ``S2C-right``; see ``route_problem``), conditions;
  the traffic side the agent was trained in (``traffic_side``: left or right,
  from the dataset; bundles made before the key have none and are refused
  wherever a side is known, see ``traffic_side_problem``); lambda and its
  form; the observation normalisation and action scaling as lists; the
  network shape; dataset sha256, seed, training steps; evaluation figures (a
  dict the caller fills); the byte size and sha256 of every other file;
  created time, testbed and torch versions; and ``manifest_sha256``, the
  sha256 of the manifest's own canonical JSON without that key, so that an
  edited field is caught.

Checking trusts nothing in the folder: every file must be listed, no file may
be missing or extra (a pickle, ``.pt`` or any other file is refused by
name), symlinks and sub-folders are refused, each file's bytes are read once
and checked for size and sha256 before they are parsed, weights are parsed by
safetensors from those same bytes (never unpickled, nothing executed), and
tensor names, dtypes and shapes must be exactly the ones the manifest's
network shape implies, every value finite, and the normalisation tensors
equal to the manifest's lists. Any failure is a ``BundleError`` naming the
file.

Size: a 36-h1-...-hk-3 actor is sum(in x out + out) float32 parameters
over its layers: the shipped 36-768-768-3 actors are 621,315 (2.49 MB, inside
TR 22.874's 2-40 MB), a 36-256-256-3 one 76,035 (0.30 MB); the critics are
not shipped; the manifest is a few kB.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
from safetensors import SafetensorError

from testbed.errors import UserError

__all__ = [
    "BUNDLE_FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "SIGNATURE",
    "ACTOR_FILE",
    "CRITIC_FILE",
    "WEIGHT_FILES",
    "PICKLE_SUFFIXES",
    "NORM_TENSORS",
    "ACTION_FIELDS",
    "ACTION_UNITS",
    "CALLER_FIELDS",
    "TRAFFIC_SIDES",
    "N_CRITICS",
    "BundleError",
    "NetworkShape",
    "CheckedBundle",
    "sha256_hex",
    "canonical_manifest_bytes",
    "manifest_sha256",
    "verify_bytes",
    "bundle_sha256_tree",
    "bundle_size",
    "read_manifest",
    "network_shape",
    "actor_tensor_shapes",
    "critic_tensor_shapes",
    "check_bundle",
    "traffic_side_problem",
    "require_traffic_side",
    "route_problem",
]

BUNDLE_FORMAT = "ldt-agent-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: detached signature over manifest.json; the only file a bundle may hold that its manifest does not list
SIGNATURE = "manifest.sig"
ACTOR_FILE = "actor.safetensors"
CRITIC_FILE = "critic.safetensors"
WEIGHT_FILES = (ACTOR_FILE, CRITIC_FILE)
PICKLE_SUFFIXES = {".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin", ".npy", ".npz", ".joblib"}
NORM_TENSORS = ("norm.obs_mean", "norm.obs_std", "norm.act_low", "norm.act_high")
ACTION_FIELDS = ("v_x", "v_y", "yaw_rate")
ACTION_UNITS = ("m/s", "m/s", "rad/s")
#: the sides a twin drives on (``testbed.twin.network.TRAFFIC_SIDES``; this layer imports no twin)
TRAFFIC_SIDES = ("left", "right")
#: TD3's twin critics: the leading axis of every critic tensor
N_CRITICS = 2
#: the one tensor dtype a bundle holds (safetensors' name for little-endian float32)
TENSOR_DTYPE = "F32"

#: keys a writer's caller may set in the manifest; everything else is written by save_bundle
CALLER_FIELDS = {
    "name": "bundle name, e.g. 'i1-left-clear'",
    "intersection": "intersection id the agent was trained for",
    "direction": "movement: straight / left / right",
    "approach": "incoming edge of the route its training evaluated and selected on (e.g. 'S2C'); absent: any",
    "route": "that route's key, approach-movement (e.g. 'S2C-right', testbed.rl.lanes.Route.key)",
    "traffic_side": "the side of the road the training data drove on: left / right (the dataset's traffic_side)",
    "conditions": "condition tags of the training data, e.g. {'weather': 'rain'}",
    "dataset": "dataset file name or path (informative)",
    "dataset_sha256": "content sha256 of the training dataset",
    "seed": "training seed",
    "training_steps": "gradient steps done",
    "evaluation": "evaluation figures, a dict filled by the caller",
    "observation": "the observation encoder's settings of the training data (layout, max_range_m, empty slot)",
    "notes": "free text",
}


class BundleError(UserError):
    """A bundle that fails a check: the message names the file and what is wrong."""

    def __init__(self, path: str | Path, file: str, message: str) -> None:
        self.path = str(path)
        self.file = file
        self.detail = message
        super().__init__(f"agent bundle {self.path}: {file}: {message}")


# --------------------------------------------------------------------------
# hashing


def sha256_hex(data: bytes) -> str:
    """sha256 of ``data`` as 64 lowercase hex digits (the form every hash in a manifest takes)."""
    return hashlib.sha256(data).hexdigest()


def canonical_manifest_bytes(manifest: Mapping[str, Any]) -> bytes:
    """The manifest as canonical JSON (sorted keys, no spaces, ASCII) without ``manifest_sha256``.

    ``ValueError`` for a value JSON cannot hold exactly (NaN, infinity): a
    canonical form must be the same bytes for every writer and reader.
    """
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def manifest_sha256(manifest: Mapping[str, Any]) -> str:
    """sha256 of ``canonical_manifest_bytes(manifest)``: what ``manifest_sha256`` must hold."""
    return sha256_hex(canonical_manifest_bytes(manifest))


def verify_bytes(manifest: Mapping[str, Any], name: str, data: bytes) -> None:
    """Check one file's complete bytes against the manifest's size and sha256.

    For a downloader: join the chunks of ``name`` and call this before
    writing the file where ``check_bundle`` will read it. ``BundleError`` if
    the manifest does not list ``name`` or the size or hash differs.
    """
    where = str(manifest.get("name", "<download>"))
    files = manifest.get("files")
    if not isinstance(files, dict) or name not in files:
        raise BundleError(where, name, "not listed in the manifest's files")
    entry = files[name]
    if not isinstance(entry, dict) or "bytes" not in entry or "sha256" not in entry:
        raise BundleError(where, MANIFEST, f"files[{name!r}] must hold 'bytes' and 'sha256'")
    if len(data) != entry["bytes"]:
        raise BundleError(where, name, f"size {len(data)} bytes, the manifest says {entry['bytes']}")
    got = sha256_hex(data)
    if got != entry["sha256"]:
        raise BundleError(where, name, f"sha256 {got} does not match the manifest's {entry['sha256']}")


def bundle_sha256_tree(path: str | Path) -> str:
    """One sha256 naming the whole bundle: over ``name\\0size\\0sha256\\n`` of every
    file, manifest included, sorted by name. Two bundles with the same files give
    the same value wherever they lie. Reads the folder as it is (no checks).
    The signature file (``manifest.sig``) is left out: signing a bundle does
    not rename it."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(path, ".", "not a folder")
    h = hashlib.sha256()
    for p in sorted(path.iterdir(), key=lambda q: q.name):
        if p.is_file() and not p.is_symlink() and p.name != SIGNATURE:
            data = p.read_bytes()
            h.update(f"{p.name}\0{len(data)}\0{sha256_hex(data)}\n".encode())
    return h.hexdigest()


def bundle_size(path: str | Path) -> dict[str, int]:
    """Bytes of each file of a bundle and their total."""
    path = Path(path)
    sizes = {p.name: p.stat().st_size for p in sorted(path.iterdir()) if p.is_file()}
    sizes["total"] = sum(sizes.values())
    return sizes


# --------------------------------------------------------------------------
# the manifest


def read_manifest(path: str | Path, data: bytes) -> dict[str, Any]:
    """Parse and check ``manifest.json``'s bytes: format, version, own hash, weight-file list.

    ``path`` only names the bundle in errors (a downloader passes the bundle
    name). What the manifest says of the weights is checked against them by
    ``check_bundle``.
    """
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise BundleError(path, MANIFEST, f"not valid JSON: {e}") from None
    if not isinstance(manifest, dict):
        raise BundleError(path, MANIFEST, "must hold a JSON object")
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(path, MANIFEST, f"format is {manifest.get('format')!r}, expected {BUNDLE_FORMAT!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BundleError(
            path, MANIFEST,
            f"format_version {manifest.get('format_version')!r} is not supported (this testbed reads {FORMAT_VERSION})",
        )
    want = manifest.get("manifest_sha256")
    try:
        got = manifest_sha256(manifest)
    except ValueError as e:
        raise BundleError(path, MANIFEST, f"cannot be made canonical: {e}") from None
    if want != got:
        raise BundleError(
            path, MANIFEST,
            f"content sha256 {got} does not match its manifest_sha256 {want!r} (edited after it was written?)",
        )
    side = manifest.get("traffic_side")
    if side is not None and side not in TRAFFIC_SIDES:
        raise BundleError(path, MANIFEST, f"traffic_side {side!r}; allowed: {', '.join(TRAFFIC_SIDES)} (or absent)")
    files = manifest.get("files")
    if not isinstance(files, dict) or ACTOR_FILE not in files:
        raise BundleError(path, MANIFEST, f"'files' must list {ACTOR_FILE}")
    for name in files:
        if name not in WEIGHT_FILES:
            raise BundleError(path, MANIFEST, f"lists {name!r}; a bundle's weight files are {list(WEIGHT_FILES)}")
    return manifest


def traffic_side_problem(meta: Mapping[str, Any], traffic_side: str) -> str | None:
    """Why an agent described by ``meta`` (its manifest, or the transfer index / signed TUF custom
    metadata, which carry the same key) must not drive on ``traffic_side``; None when it may.

    Why: an agent trained on right-hand networks drives a left-hand world as if the lanes were
    mirrored (it keeps to the wrong side, yields the wrong way); nothing else in a bundle tells the
    two apart. A bundle without the key was made before bundles recorded the side: it is refused
    too (the shipped ones were replaced), rather than guessed."""
    if traffic_side not in TRAFFIC_SIDES:
        raise ValueError(f"traffic side {traffic_side!r}; allowed: {', '.join(TRAFFIC_SIDES)}")
    side = meta.get("traffic_side")
    if side == traffic_side:
        return None
    if side is None:
        return (f"names no traffic side (a bundle made before bundles recorded it); this world drives on the "
                f"{traffic_side}: retrain it from a dataset of that side")
    return f"was trained for {side}-hand traffic; this world drives on the {traffic_side}"


def require_traffic_side(path: str | Path, manifest: Mapping[str, Any], traffic_side: str) -> None:
    """``BundleError`` (naming the bundle's manifest) when ``traffic_side_problem`` finds one."""
    problem = traffic_side_problem(manifest, traffic_side)
    if problem is not None:
        raise BundleError(path, MANIFEST, problem)


def _twin_id(value: Any) -> str | None:
    """``1``, ``"1"`` and ``"intersection-1"`` as one id (``testbed.bundles.store.normalize_intersection``)."""
    if value is None:
        return None
    s = str(value).strip().lower()
    return f"intersection-{int(s)}" if s.isdigit() else s


def route_problem(meta: Mapping[str, Any], direction: str, approach: str | None = None,
                  intersection: Any = None) -> str | None:
    """Why an agent described by ``meta`` (its manifest, or a TUF target's custom metadata, which
    carries the same keys) must not drive the ``direction`` movement from ``approach``; None when it may.

    Why: an agent learns one movement's path, so a right-turn agent given a left turn steers for the
    wrong exit; nothing at run time would say so. The movement (``direction``) must always be equal.
    The approach binds at the agent's own twin only (``intersection`` equal to the manifest's; not
    given: assumed the same): another twin's edge of the same name is another road, and driving an
    agent at a twin it was not trained at is the paper's cross-check (local #1 on route #2). A
    bundle that names no approach (made before bundles recorded one) serves every approach of its
    movement."""
    trained = str(meta.get("direction") or "").strip().lower()
    want = str(direction).strip().lower()
    if trained != want:
        asked = f" ({approach}-{want})" if approach is not None else ""
        return (f"was trained for the {trained or 'unnamed'} movement ({meta.get('route') or 'no route named'}); "
                f"this route{asked} is a {want} movement")
    own = meta.get("approach")
    if approach is None or own is None:
        return None
    if intersection is not None and _twin_id(meta.get("intersection")) != _twin_id(intersection):
        return None
    if str(own) != str(approach):
        return (f"was trained for route {meta.get('route') or f'{own}-{trained}'} at {meta.get('intersection')}; "
                f"this route is {approach}-{want}")
    return None


@dataclass(frozen=True)
class NetworkShape:
    """The layer sizes a manifest's ``network`` declares: an MLP obs_dim -> hidden... -> act_dim."""

    obs_dim: int
    act_dim: int
    hidden_sizes: tuple[int, ...]
    #: the twin critics' widths (``network.critic.hidden_sizes``); None: as wide as the actor
    critic_hidden_sizes: tuple[int, ...] | None = None


def network_shape(path: str | Path, manifest: Mapping[str, Any]) -> NetworkShape:
    """The manifest's ``network`` as a ``NetworkShape``.

    ``BundleError`` if a size is missing or not a positive integer.
    """
    net = manifest.get("network")
    if not isinstance(net, dict):
        raise BundleError(path, MANIFEST, "'network' must be an object")
    try:
        obs_dim, act_dim, hidden = net["obs_dim"], net["act_dim"], net["hidden_sizes"]
    except KeyError as e:
        raise BundleError(path, MANIFEST, f"bad network shape: 'network' has no {e.args[0]!r}") from None
    if not isinstance(hidden, list) or not hidden:
        raise BundleError(path, MANIFEST, f"bad network shape: hidden_sizes must be a non-empty list, got {hidden!r}")
    sizes = (("obs_dim", obs_dim), ("act_dim", act_dim), *((f"hidden_sizes[{i}]", h) for i, h in enumerate(hidden)))
    for what, v in sizes:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise BundleError(path, MANIFEST, f"bad network shape: {what} must be a positive integer, got {v!r}")
    critic = net.get("critic")
    critic_hidden = critic.get("hidden_sizes") if isinstance(critic, dict) else None
    if critic_hidden is not None:
        if not isinstance(critic_hidden, list) or not critic_hidden or any(
                isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in critic_hidden):
            raise BundleError(path, MANIFEST, "bad network shape: critic.hidden_sizes must be a non-empty list of "
                              f"positive integers, got {critic_hidden!r}")
        critic_hidden = tuple(critic_hidden)
    return NetworkShape(obs_dim=obs_dim, act_dim=act_dim, hidden_sizes=tuple(hidden),
                        critic_hidden_sizes=critic_hidden)


def actor_tensor_shapes(net: NetworkShape) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the tensors ``actor.safetensors`` must hold: the layers, then the normalisation."""
    sizes = [net.obs_dim, *net.hidden_sizes, net.act_dim]
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        out[f"actor.{i}.weight"] = (sizes[i], sizes[i + 1])
        out[f"actor.{i}.bias"] = (sizes[i + 1],)
    out.update({
        "norm.obs_mean": (net.obs_dim,), "norm.obs_std": (net.obs_dim,),
        "norm.act_low": (net.act_dim,), "norm.act_high": (net.act_dim,),
    })
    return out


def critic_tensor_shapes(net: NetworkShape) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the tensors ``critic.safetensors`` must hold (the twin critics, ensemble axis first)."""
    hidden = net.hidden_sizes if net.critic_hidden_sizes is None else net.critic_hidden_sizes
    sizes = [net.obs_dim + net.act_dim, *hidden, 1]
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        out[f"critic.{i}.weight"] = (N_CRITICS, sizes[i], sizes[i + 1])
        out[f"critic.{i}.bias"] = (N_CRITICS, 1, sizes[i + 1])
    return out


# --------------------------------------------------------------------------
# checking a folder


@dataclass(frozen=True)
class CheckedBundle:
    """A bundle that passed every check: its manifest and its tensors (float32 numpy, read-only)."""

    path: Path
    manifest: dict[str, Any]
    actor: dict[str, np.ndarray]
    critic: dict[str, np.ndarray] | None
    tree_sha256: str
    signed: bool

    @property
    def network(self) -> NetworkShape:
        return network_shape(self.path, self.manifest)


def _tensors(path: Path, name: str, data: bytes, expected: Mapping[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Parse safetensors ``data`` (safetensors' own parser: header bounds, offsets, coverage), check names,
    dtypes, shapes and finiteness, and return the tensors as read-only float32 arrays."""
    try:
        entries = safetensors.deserialize(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise BundleError(path, name, f"not a valid safetensors file: {e}") from None
    found = {k: v for k, v in entries}
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    if missing or extra:
        raise BundleError(path, name,
                          f"tensor names differ from the manifest's network: missing {missing}, unexpected {extra}")
    out: dict[str, np.ndarray] = {}
    for k, shape in expected.items():
        t = found[k]
        if t["dtype"] != TENSOR_DTYPE:
            raise BundleError(path, name, f"tensor {k} is {t['dtype']}, expected float32 ({TENSOR_DTYPE})")
        if tuple(t["shape"]) != tuple(shape):
            raise BundleError(path, name, f"tensor {k} has shape {tuple(t['shape'])}, "
                                          f"the manifest's network implies {tuple(shape)}")
        arr = np.frombuffer(bytes(t["data"]), dtype="<f4").reshape(shape).astype(np.float32, copy=False)
        if not np.isfinite(arr).all():
            raise BundleError(path, name, f"tensor {k} holds NaN or infinite values")
        out[k] = arr
    return out


def _check_against_manifest(path: Path, manifest: Mapping[str, Any], actor: Mapping[str, np.ndarray]) -> None:
    """The manifest's normalisation lists must equal the tensors the policy will use."""
    try:
        pairs = {
            "norm.obs_mean": manifest["observation_normalization"]["mean"],
            "norm.obs_std": manifest["observation_normalization"]["std"],
            "norm.act_low": manifest["action_scale"]["low"],
            "norm.act_high": manifest["action_scale"]["high"],
        }
    except (KeyError, TypeError):
        raise BundleError(path, MANIFEST, "observation_normalization / action_scale missing or malformed") from None
    for k, listed in pairs.items():
        try:
            arr = np.asarray(listed, dtype=np.float32)
        except (TypeError, ValueError):
            raise BundleError(path, MANIFEST, f"{k} list is not numeric") from None
        if arr.shape != actor[k].shape or not np.array_equal(arr, actor[k]):
            raise BundleError(path, ACTOR_FILE, f"tensor {k} differs from the manifest's values")


def check_bundle(path: str | Path) -> CheckedBundle:
    """Verify the bundle folder at ``path`` (every check of the module doc); ``BundleError`` naming the file."""
    path = Path(path)
    if not path.exists():
        raise BundleError(path, ".", "no such bundle folder")
    if not path.is_dir():
        raise BundleError(path, ".", "not a folder")
    entries = sorted(path.iterdir(), key=lambda p: p.name)
    names = {p.name for p in entries}
    for p in entries:
        if p.is_symlink():
            raise BundleError(path, p.name, "is a symlink; a bundle holds plain files only")
        if not p.is_file():
            raise BundleError(path, p.name, "is not a plain file; a bundle holds no sub-folders")
        if p.suffix.lower() in PICKLE_SUFFIXES:
            raise BundleError(path, p.name,
                              "pickle-capable file; bundles hold safetensors and JSON only, and nothing is unpickled")
    if MANIFEST not in names:
        raise BundleError(path, MANIFEST, "missing")
    manifest = read_manifest(path, (path / MANIFEST).read_bytes())
    listed = set(manifest["files"])
    for n in sorted(names - listed - {MANIFEST, SIGNATURE}):  # the signature is checked by the caller
        raise BundleError(path, n, "unexpected file, not listed in the manifest")
    for n in sorted(listed - names):
        raise BundleError(path, n, "missing (listed in the manifest)")
    blobs: dict[str, bytes] = {}
    for n in sorted(listed):
        data = (path / n).read_bytes()  # read once: what is checked is what is parsed
        try:
            verify_bytes(manifest, n, data)
        except BundleError as e:
            raise BundleError(path, n, e.detail) from None
        blobs[n] = data

    net = network_shape(path, manifest)
    actor = _tensors(path, ACTOR_FILE, blobs[ACTOR_FILE], actor_tensor_shapes(net))
    if not bool((actor["norm.obs_std"] > 0).all()) or not bool((actor["norm.act_high"] > actor["norm.act_low"]).all()):
        raise BundleError(path, ACTOR_FILE, "norm.obs_std must be > 0 and norm.act_high > norm.act_low")
    _check_against_manifest(path, manifest, actor)
    critic = None
    if CRITIC_FILE in blobs:
        critic = _tensors(path, CRITIC_FILE, blobs[CRITIC_FILE], critic_tensor_shapes(net))
    return CheckedBundle(path=path, manifest=manifest, actor=actor, critic=critic,
                         tree_sha256=bundle_sha256_tree(path), signed=SIGNATURE in names)
