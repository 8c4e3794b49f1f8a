"""Agent bundles from and to the trained network: ``save_bundle`` and ``load_bundle``, the torch part.

Who does what: ``save_bundle`` writes a trained ``TD3BC`` as a bundle folder;
``load_bundle`` checks it (``testbed.bundles.manifest.check_bundle``: every
file listed and hashed, tensors parsed by safetensors and checked against the
manifest's network) and returns a ``LoadedAgent`` whose ``act`` runs the
policy in numpy. The folder format itself, and everything a node needs to
serve or download a bundle without torch, is ``testbed.bundles``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save as st_save

from testbed import __version__ as TESTBED_VERSION
from testbed.bundles.manifest import (
    ACTION_FIELDS,
    ACTION_UNITS,
    ACTOR_FILE,
    BUNDLE_FORMAT,
    CALLER_FIELDS,
    CRITIC_FILE,
    FORMAT_VERSION,
    MANIFEST,
    SIGNATURE,
    WEIGHT_FILES,
    check_bundle,
    manifest_sha256,
    sha256_hex,
)
from testbed.config import json_default
from testbed.errors import UserError
from testbed.rl.td3bc import (
    TD3BC,
    Normalizer,
    NumpyPolicy,
    TD3BCConfig,
    actor_param_shapes,
    critic_param_shapes,
)

__all__ = ["LoadedAgent", "save_bundle", "load_bundle"]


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
            {"n": 2, "hidden_sizes": list(cfg.critic_widths),
             "parameters": sum(math.prod(s) for _, s in critic_param_shapes(cfg))}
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
    direction, traffic_side, conditions, dataset_sha256, seed, training_steps, evaluation, ...);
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
        "traffic_side": fields.pop("traffic_side", None),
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
        "files": {name: {"bytes": len(b), "sha256": sha256_hex(b)} for name, b in sorted(blobs.items())},
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "testbed_version": TESTBED_VERSION,
        "torch_version": torch.__version__,
    }
    for key in ("approach", "route"):  # the route its evaluation and selection drove; absent: not named
        if fields.get(key) is not None:
            manifest[key] = str(fields.pop(key))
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


def load_bundle(path: str | Path, *, load_critic: bool = False) -> LoadedAgent:
    """Verify the bundle at ``path`` (``check_bundle``) and return a ``LoadedAgent``; ``BundleError``
    naming the file."""
    checked = check_bundle(path)
    actor = checked.actor
    layers = len(checked.network.hidden_sizes) + 1
    weights = [np.array(actor[f"actor.{i}.{part}"]) for i in range(layers) for part in ("weight", "bias")]
    norm = Normalizer(*(np.array(actor[k]) for k in ("norm.obs_mean", "norm.obs_std", "norm.act_low", "norm.act_high")))
    critic = None
    if load_critic and checked.critic is not None:
        critic = {k: torch.from_numpy(np.array(v)) for k, v in checked.critic.items()}
    return LoadedAgent(path=checked.path, manifest=checked.manifest, policy=NumpyPolicy(weights, norm),
                       tree_sha256=checked.tree_sha256, critic=critic)
