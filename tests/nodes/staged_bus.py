"""A run's bus staged without its nodes, for the access-control tests that open sessions in the names
of a run's identities (tests/nodes/test_tap_bus.py, test_tap_links.py, test_cp_encoding_bus.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from testbed.nodes import bus, pki
from testbed.nodes.orchestrator import make_plan, plan_ports
from testbed.runs.scenario import parse_scenario

RSU = "rsu-1"


def open_in_name_of(plan: Any, who: tuple[str, str] | None, opener: Callable[[], zenoh.Session]) -> zenoh.Session:
    """``opener()`` with the identity ``who`` (role, id) of ``plan``'s bus, or with none (``who`` None)."""
    bus.use_identity(bus.identity_for(plan, *who) if who else None)
    try:
        return opener()
    finally:
        bus.use_identity(None)


class StagedBus:
    """One RSU at intersection 1 and ``cavs`` on a ``mode`` (closed or open) bus: the plan with its
    credentials, and every session or declaration a test opens, closed by :meth:`close`."""

    def __init__(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str, cavs: list[str], mode: str,
                 **scenario: Any) -> None:
        monkeypatch.setenv(pki.SECRETS_BASE_ENV, str(tmp_path / "secrets"))
        scn = parse_scenario({"name": name, "seed": 5, "duration_s": 10.0, "warmup_s": 1.0,
                              "rsus": [{"id": RSU, "intersection": 1, "density": "low"}],
                              "cavs": [{"id": c, "rsu": RSU} for c in cavs], "security": {"bus": mode},
                              **scenario}, source="test.yaml")
        self.secrets = pki.RunSecrets.create(f"test-{name}")
        self.plan = bus.stage_bus(make_plan(scn, tmp_path / "run"), self.secrets, valid_s=600.0)
        self.sessions: list = []

    def open_as(self, who: tuple[str, str], opener: Callable[[], zenoh.Session]) -> zenoh.Session:
        """``opener()`` with the identity ``who`` (role, id) of the plan; the session is closed at the end."""
        s = open_in_name_of(self.plan, who, opener)
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.sessions):
            (s.close if isinstance(s, zenoh.Session) else s.undeclare)()
        self.secrets.remove()
        bus.release_ports(plan_ports(self.plan))
