"""Agent bundles: the folder an RSU serves and a CAV downloads, verified before use.

Who does what: ``save_bundle`` writes a trained ``TD3BC`` as a folder;
``load_bundle`` checks it and returns a ``LoadedAgent`` whose ``act`` runs the
policy in numpy; ``verify_bytes`` checks one file's bytes against a manifest
(for a downloader that receives chunks); ``bundle_sha256_tree`` names a
bundle by its content.

A bundle is a folder (``agents/<name>/``) holding exactly:

* ``actor.safetensors``: the actor's weights (``actor.<i>.weight`` shaped
  (in, out) so that a layer is ``x @ W + b``, ``actor.<i>.bias``) and the
  tensors that map physical units: ``norm.obs_mean``, ``norm.obs_std`` (std
  + eps), ``norm.act_low``, ``norm.act_high`` (the [-1, 1] action scaling);
* optionally ``critic.safetensors``: both critics (``critic.<i>.weight``
  (2, in, out), ``critic.<i>.bias`` (2, 1, out));
* optionally ``manifest.sig``: the operator's detached Ed25519 signature over
  the exact bytes of ``manifest.json`` (written by
  ``testbed.nodes.signing.sign_bundle``). It is the one file the manifest
  cannot list (it signs the manifest), so loading accepts it unlisted, as a
  plain file, without reading it: checking it needs the trusted public key,
  which is the caller's (``signing.verify_bundle_signature``; the CAV's
  downloader checks it before it fetches the weights). It is left out of
  ``bundle_sha256_tree``: the tree names the content, and signing (or
  re-signing with another key) does not change what the agent is;
* ``manifest.json``: format and version; intersection, direction, conditions;
  lambda and its form; the observation normalisation and action scaling as
  lists; the network shape; dataset sha256, seed, training steps; evaluation
  figures (a dict the caller fills); the byte size and sha256 of every other
  file; created time, testbed and torch versions; and ``manifest_sha256``, the
  sha256 of the manifest's own canonical JSON without that key, so that an
  edited field is caught.

Loading trusts nothing in the folder: every file must be listed, no file may
be missing or extra (a pickle, ``.pt`` or any other file is refused by
name), symlinks and sub-folders are refused, each file's bytes are read once
and checked for size and sha256 before they are parsed, weights are parsed by
safetensors from those same bytes (never unpickled, nothing executed), and
tensor names, dtypes and shapes must be exactly the ones the manifest's
network shape implies. Any failure is a ``BundleError`` naming the file.

Size: a 36-256-256-3 actor is 76,035 float32 parameters, so
``actor.safetensors`` is about 0.30 MB and the twin critics (152,578
parameters) add 0.61 MB; the manifest is a few kB.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from testbed import __version__ as TESTBED_VERSION
from testbed.config import json_default
from testbed.errors import UserError
from testbed.rl.td3bc import (
    TD3BC,
    TD3BCConfig,
    NumpyPolicy,
    actor_param_shapes,
    critic_param_shapes,
)

__all__ = [
    "BUNDLE_FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "SIGNATURE",
    "ACTOR_FILE",
    "CRITIC_FILE",
    "BundleError",
    "LoadedAgent",
    "save_bundle",
    "load_bundle",
    "verify_bytes",
    "bundle_sha256_tree",
    "manifest_sha256",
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

#: keys a caller may pass in ``manifest_fields``; everything else is written by save_bundle
CALLER_FIELDS = {
    "name": "bundle name, e.g. 'i1-left-clear'",
    "intersection": "intersection id the agent was trained for",
    "direction": "movement: straight / left / right",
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


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _canonical(manifest: Mapping[str, Any]) -> bytes:
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def manifest_sha256(manifest: Mapping[str, Any]) -> str:
    """sha256 of the manifest's canonical JSON (sorted keys, no spaces) without ``manifest_sha256``."""
    return _sha256(_canonical(manifest))


def verify_bytes(manifest: Mapping[str, Any], name: str, data: bytes) -> None:
    """Check one file's complete bytes against the manifest's size and sha256.

    For a downloader: join the chunks of ``name`` and call this before
    writing the file where ``load_bundle`` will read it. ``BundleError`` if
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
    got = _sha256(data)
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
            h.update(f"{p.name}\0{len(data)}\0{_sha256(data)}\n".encode())
    return h.hexdigest()


# --------------------------------------------------------------------------
# saving


def _network(cfg: TD3BCConfig, with_critic: bool) -> dict[str, Any]:
    return {
        "obs_dim": cfg.obs_dim,
        "act_dim": cfg.act_dim,
        "hidden_sizes": list(cfg.hidden_sizes),
        "activation": "relu",
        "output": "tanh, then act_low + (y + 1) / 2 * (act_high - act_low)",
        "layout": "x @ W + b, W shaped (in, out)",
        "actor_parameters": sum(math.prod(s) for _, s in actor_param_shapes(cfg)),
        "critic": (
            {"n": 2, "parameters": sum(math.prod(s) for _, s in critic_param_shapes(cfg))}
            if with_critic
            else None
        ),
    }


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float32)]


def save_bundle(
    path: str | Path,
    agent: TD3BC,
    manifest_fields: Mapping[str, Any] | None = None,
    *,
    include_critic: bool = False,
) -> Path:
    """Write ``agent`` as a bundle folder at ``path`` and return ``path``.

    ``manifest_fields``: the caller's keys (see ``CALLER_FIELDS``: intersection,
    direction, conditions, dataset_sha256, seed, training_steps, evaluation, ...);
    an unknown key is an error. The folder is built beside ``path`` and renamed
    into place, so a reader never sees half a bundle; an existing bundle at
    ``path`` is replaced, any other existing folder is refused.
    """
    path = Path(path)
    fields = dict(manifest_fields or {})
    unknown = sorted(set(fields) - set(CALLER_FIELDS))
    if unknown:
        raise UserError(f"save_bundle: unknown manifest field(s) {unknown}; allowed: {sorted(CALLER_FIELDS)}")
    cfg, norm = agent.cfg, agent.norm
    meta = {"format": BUNDLE_FORMAT, "format_version": str(FORMAT_VERSION)}
    blobs = {ACTOR_FILE: st_save(agent.actor_tensors(), metadata=meta | {"content": "actor"})}
    if include_critic:
        blobs[CRITIC_FILE] = st_save(agent.critic_tensors(), metadata=meta | {"content": "critic"})
    manifest: dict[str, Any] = {
        "format": BUNDLE_FORMAT,
        "format_version": FORMAT_VERSION,
        "name": fields.pop("name", path.name),
        "intersection": fields.pop("intersection", None),
        "direction": fields.pop("direction", None),
        "conditions": fields.pop("conditions", {}),
        "algorithm": "TD3+BC",
        "lambda": float(cfg.lambda_),
        "lambda_form": cfg.form,
        "lambda_note": (
            "lambda_eff = lambda / mean|Q| (lambda plays TD3+BC's alpha)"
            if cfg.form == "normalized"
            else "lambda_eff = lambda (raw: pi = argmax lambda*Q - (pi - a)^2)"
        ),
        "observation_normalization": {
            "mean": _floats(norm.obs_mean),
            "std": _floats(norm.obs_std),
            "eps": float(cfg.obs_eps),
            "formula": "(obs - mean) / std, std already includes eps",
        },
        "action_scale": {
            "fields": list(ACTION_FIELDS),
            "units": list(ACTION_UNITS),
            "low": _floats(norm.act_low),
            "high": _floats(norm.act_high),
            "method": cfg.action_scaling,
            "formula": "action = low + (tanh_output + 1) / 2 * (high - low)",
        },
        "network": _network(cfg, include_critic),
        "td3bc_config": cfg.to_dict(),
        "dataset": fields.pop("dataset", None),
        "dataset_sha256": fields.pop("dataset_sha256", None),
        "seed": fields.pop("seed", agent.seed),
        "training_steps": fields.pop("training_steps", agent.total_it),
        "evaluation": fields.pop("evaluation", {}),
        "observation": fields.pop("observation", {}),
        "notes": fields.pop("notes", ""),
        "files": {name: {"bytes": len(b), "sha256": _sha256(b)} for name, b in sorted(blobs.items())},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "testbed_version": TESTBED_VERSION,
        "torch_version": torch.__version__,
    }
    manifest = json.loads(json.dumps(_finite(manifest), default=json_default, allow_nan=False))
    manifest["manifest_sha256"] = manifest_sha256(manifest)

    if path.exists():
        if not path.is_dir():
            raise UserError(f"save_bundle: {path} exists and is not a folder")
        names = {p.name for p in path.iterdir()}
        if names and (MANIFEST not in names or not names <= {MANIFEST, SIGNATURE, *WEIGHT_FILES}):
            raise UserError(f"save_bundle: {path} holds files that are not an agent bundle; refusing to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    for name, b in blobs.items():
        _write(tmp / name, b)
    _write(tmp / MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode())
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old)
    else:
        os.replace(tmp, path)
    return path


def _finite(o: Any) -> Any:
    """NaN and infinities (e.g. a figure with no held-out data) become null in JSON."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


def _write(p: Path, data: bytes) -> None:
    with open(p, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


# --------------------------------------------------------------------------
# loading


@dataclass
class LoadedAgent:
    """A verified bundle: its manifest and a numpy policy in physical units."""

    path: Path
    manifest: dict[str, Any]
    policy: NumpyPolicy
    tree_sha256: str
    critic: dict[str, torch.Tensor] | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.manifest["network"]["obs_dim"])

    @property
    def act_dim(self) -> int:
        return int(self.manifest["network"]["act_dim"])

    def act(self, obs: np.ndarray) -> np.ndarray:
        """``[v_x, v_y, yaw_rate]`` (m/s, m/s, rad/s) for one observation (36,) or a batch (N, 36)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {obs.shape[-1]} values, the agent takes {self.obs_dim}")
        return self.policy.act(obs)


def _read_manifest(path: Path, data: bytes) -> dict[str, Any]:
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
            path, MANIFEST, f"format_version {manifest.get('format_version')!r} is not supported (this testbed reads {FORMAT_VERSION})"
        )
    want = manifest.get("manifest_sha256")
    try:
        got = manifest_sha256(manifest)
    except ValueError as e:
        raise BundleError(path, MANIFEST, f"cannot be made canonical: {e}") from None
    if want != got:
        raise BundleError(
            path, MANIFEST, f"content sha256 {got} does not match its manifest_sha256 {want!r} (edited after it was written?)"
        )
    files = manifest.get("files")
    if not isinstance(files, dict) or ACTOR_FILE not in files:
        raise BundleError(path, MANIFEST, f"'files' must list {ACTOR_FILE}")
    for name in files:
        if name not in WEIGHT_FILES:
            raise BundleError(path, MANIFEST, f"lists {name!r}; a bundle's weight files are {list(WEIGHT_FILES)}")
    return manifest


def _config_of(path: Path, manifest: dict[str, Any]) -> TD3BCConfig:
    net = manifest.get("network")
    if not isinstance(net, dict):
        raise BundleError(path, MANIFEST, "'network' must be an object")
    try:
        obs_dim, act_dim = int(net["obs_dim"]), int(net["act_dim"])
        hidden = tuple(int(h) for h in net["hidden_sizes"])
        return TD3BCConfig(obs_dim=obs_dim, act_dim=act_dim, hidden_sizes=hidden)
    except (KeyError, TypeError, ValueError, UserError) as e:
        raise BundleError(path, MANIFEST, f"bad network shape: {e}") from None


def _check_tensors(path: Path, name: str, tensors: dict[str, torch.Tensor], expected: dict[str, tuple[int, ...]]) -> None:
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise BundleError(path, name, f"tensor names differ from the manifest's network: missing {missing}, unexpected {extra}")
    for k, shape in expected.items():
        t = tensors[k]
        if t.dtype != torch.float32:
            raise BundleError(path, name, f"tensor {k} is {t.dtype}, expected float32")
        if tuple(t.shape) != tuple(shape):
            raise BundleError(path, name, f"tensor {k} has shape {tuple(t.shape)}, the manifest's network implies {tuple(shape)}")
        if not torch.isfinite(t).all():
            raise BundleError(path, name, f"tensor {k} holds NaN or infinite values")


def load_bundle(path: str | Path, *, load_critic: bool = False) -> LoadedAgent:
    """Verify the bundle at ``path`` (see module doc) and return a ``LoadedAgent``."""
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
            raise BundleError(path, p.name, "pickle-capable file; bundles hold safetensors and JSON only, and nothing is unpickled")
    if MANIFEST not in names:
        raise BundleError(path, MANIFEST, "missing")
    manifest_bytes = (path / MANIFEST).read_bytes()
    manifest = _read_manifest(path, manifest_bytes)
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

    cfg = _config_of(path, manifest)

    def parse(n: str) -> dict[str, torch.Tensor]:
        try:
            return st_load(blobs[n])
        except (SafetensorError, ValueError, RuntimeError) as e:
            raise BundleError(path, n, f"not a valid safetensors file: {e}") from None

    actor = parse(ACTOR_FILE)
    expected = dict(actor_param_shapes(cfg))
    expected.update({
        "norm.obs_mean": (cfg.obs_dim,), "norm.obs_std": (cfg.obs_dim,),
        "norm.act_low": (cfg.act_dim,), "norm.act_high": (cfg.act_dim,),
    })
    _check_tensors(path, ACTOR_FILE, actor, expected)
    if not bool((actor["norm.obs_std"] > 0).all()) or not bool((actor["norm.act_high"] > actor["norm.act_low"]).all()):
        raise BundleError(path, ACTOR_FILE, "norm.obs_std must be > 0 and norm.act_high > norm.act_low")
    _check_against_manifest(path, manifest, actor)
    critic = None
    if CRITIC_FILE in blobs:
        tensors = parse(CRITIC_FILE)
        _check_tensors(path, CRITIC_FILE, tensors, dict(critic_param_shapes(cfg)))
        critic = tensors if load_critic else None
    policy = NumpyPolicy.from_tensors(actor)
    return LoadedAgent(path=path, manifest=manifest, policy=policy, tree_sha256=bundle_sha256_tree(path), critic=critic)


def _check_against_manifest(path: Path, manifest: dict[str, Any], actor: dict[str, torch.Tensor]) -> None:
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
        if arr.shape != tuple(actor[k].shape) or not np.array_equal(arr, actor[k].numpy()):
            raise BundleError(path, ACTOR_FILE, f"tensor {k} differs from the manifest's values")


def bundle_size(path: str | Path) -> dict[str, int]:
    """Bytes of each file of a bundle and their total."""
    path = Path(path)
    sizes = {p.name: p.stat().st_size for p in sorted(path.iterdir()) if p.is_file()}
    sizes["total"] = sum(sizes.values())
    return sizes


__all__.append("bundle_size")
