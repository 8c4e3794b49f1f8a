"""Reading YAML configuration with the key path kept for every error.

Every profile of the project (links, twins, scenarios) is read through ``Reader``:
an unknown key, a wrong type or an out-of-range value raises ``ProfileError``
naming the file, the key path (``both.loss.p``) and what is allowed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import yaml

from testbed.errors import ProfileError


class Reader:
    """Reads one mapping of a YAML document, keeping the key path for error messages."""

    def __init__(self, source: str, path: str, data: Any) -> None:
        self.source = source
        self.path = path
        if not isinstance(data, Mapping):
            self.fail("", f"expected a mapping, got {kind(data)}")
        self.data = data
        self.used: set[str] = set()

    def fail(self, key: str, message: str) -> None:
        raise ProfileError(self.source, self.key(key), message)

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path and key else (self.path or key)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str) -> Any:
        self.used.add(key)
        return self.data[key]

    def sub(self, key: str) -> "Reader":
        return Reader(self.source, self.key(key), self.raw(key))

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        min_exclusive: bool = False,
        required: bool = False,
    ) -> float | None:
        if key not in self.data:
            if required:
                self.fail(key, "is required;" + range_text(minimum, maximum, min_exclusive))
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected a number, got {kind(value)} {value!r}")
        try:
            value = float(value)
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):
            self.fail(key, f"{value} is not finite;{range_text(minimum, maximum, min_exclusive)}")
        too_low = minimum is not None and (value <= minimum if min_exclusive else value < minimum)
        too_high = maximum is not None and value > maximum
        if too_low or too_high:
            self.fail(key, f"{fmt(value)} is out of range;{range_text(minimum, maximum, min_exclusive)}")
        return value

    def integer(
        self, key: str, default: int, *, minimum: int | None = None, maximum: int | None = None
    ) -> int:
        if key not in self.data:
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"expected an integer, got {kind(value)} {value!r}")
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            self.fail(key, f"{value} is out of range;{range_text(minimum, maximum, False)}")
        return value

    def choice(self, key: str, default: str, allowed: tuple[str, ...]) -> str:
        if key not in self.data:
            return default
        value = self.raw(key)
        if value not in allowed:
            self.fail(key, f"{value!r} is not allowed; allowed: {', '.join(allowed)}")
        return value

    def text(self, key: str, default: str = "", *, required: bool = False) -> str:
        if key not in self.data:
            if required:
                self.fail(key, "is required (a string)")
            return default
        value = self.raw(key)
        if value is None and not required:
            return default
        if not isinstance(value, str) or (required and not value.strip()):
            self.fail(key, f"expected a non-empty string, got {kind(value)} {value!r}")
        return value

    def finish(self, allowed: tuple[str, ...]) -> None:
        """Reject keys nobody read: a misspelt key must not pass silently."""
        for key in self.data:
            if key not in self.used:
                self.fail(str(key), f"unknown key; allowed here: {', '.join(allowed)}")


def kind(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a mapping"
    return {list: "a list", str: "a string", bool: "a boolean", int: "an integer", float: "a number",
            type(None): "nothing (null)"}.get(type(value), type(value).__name__)


def fmt(value: float) -> str:
    return f"{value:g}"


def range_text(minimum: float | None, maximum: float | None, min_exclusive: bool) -> str:
    parts = []
    if minimum is not None:
        parts.append(f"> {fmt(minimum)}" if min_exclusive else f">= {fmt(minimum)}")
    if maximum is not None:
        parts.append(f"<= {fmt(maximum)}")
    return f" allowed: {' and '.join(parts)}" if parts else ""


# ----------------------------------------------------------------------------- profile files

_REPO = Path(__file__).resolve().parents[1]
REPO_ROOT = _REPO  # the checkout: profiles/, agents/, kpi/ live here


def profile_dirs(kind: str) -> list[Path]:
    """Where a bare profile name is looked up: ./profiles/KIND, then the package's own."""
    dirs = [Path.cwd() / "profiles" / kind, _REPO / "profiles" / kind]
    return [d for i, d in enumerate(dirs) if d not in dirs[:i]]


def resolve_profile(name_or_path: str | Path, kind: str, what: str) -> Path:
    """``wifi-5ghz`` or ``path/to/x.yaml`` as an existing file of ``profiles/KIND``, or an
    error naming what was asked for and the profiles that exist."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml") or candidate.parent != Path("."):
        if candidate.is_file():
            return candidate
        raise ProfileError(str(candidate), "", f"{what} file does not exist")
    for directory in profile_dirs(kind):
        for suffix in (".yaml", ".yml"):
            path = directory / f"{name_or_path}{suffix}"
            if path.is_file():
                return path
    known = sorted({p.stem for d in profile_dirs(kind) if d.is_dir() for p in d.glob("*.y*ml")})
    raise ProfileError(str(name_or_path), "", f"no such {what}; known: {', '.join(known) or 'none'}")


def list_profile_files(kind: str) -> list[Path]:
    """Every profile file of ``profiles/KIND`` in the search path; the first of each name wins."""
    seen: dict[str, Path] = {}
    for directory in profile_dirs(kind):
        if directory.is_dir():
            for path in sorted(directory.glob("*.y*ml")):
                seen.setdefault(path.stem, path)
    return list(seen.values())


def read_yaml(path: Path) -> Any:
    """A YAML file's data, or a ProfileError naming the file and the line that is wrong."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ProfileError(str(path), "", f"not a text file (UTF-8 decoding failed at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ProfileError(str(path), where, f"not valid YAML: {getattr(exc, 'problem', exc)}") from None


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for what metadata holds besides plain types: numpy scalars
    and arrays, paths."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
