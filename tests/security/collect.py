"""What a zenoh subscriber of an attack test received, read from the test's thread."""

from __future__ import annotations

import threading
from collections.abc import Callable


def collector() -> tuple[Callable, Callable[[], list[bytes]]]:
    """A subscriber callback and a reader of every payload it got so far (zenoh calls back on its own
    threads, so the list is read under a lock)."""
    got: list[bytes] = []
    lock = threading.Lock()

    def on(sample) -> None:  # noqa: ANN001 - a zenoh.Sample
        with lock:
            got.append(sample.payload.to_bytes())

    def now() -> list[bytes]:
        with lock:
            return list(got)
    return on, now
