"""Scheduled outages: windows, relative to the link's start, when nothing gets through."""

from __future__ import annotations

from testbed.net.profile import OutageSpec


class OutageSchedule:
    def __init__(self, specs: tuple[OutageSpec, ...], start_ns: int) -> None:
        self.start_ns = start_ns
        self.windows = [
            (round(s.start_s * 1e9), round(s.duration_s * 1e9), round(s.every_s * 1e9) if s.every_s else 0)
            for s in specs
        ]

    def active(self, t_ns: int) -> bool:
        if not self.windows:
            return False
        rel = t_ns - self.start_ns
        for start, duration, every in self.windows:
            if rel < start:
                continue
            offset = (rel - start) % every if every else rel - start
            if offset < duration:
                return True
        return False
