"""Recorded traffic shared by the rl tests: a short log of intersection 1 and its straight-movement dataset."""

from __future__ import annotations

from pathlib import Path

import pytest


def record_dataset(folder: Path, minutes: float, seed: int, density: str, direction: str) -> tuple[Path, Path]:
    """Record ``minutes`` of intersection 1 into ``folder`` and build the ``direction`` dataset: (log, dataset)."""
    from testbed.rl.dataset import build_dataset
    from testbed.twin.record import record

    log = folder / "i1.parquet"
    record(1, density, minutes=minutes, seed=seed, out=log, progress=False)
    path = folder / f"i1-{direction}.npz"
    build_dataset([log], 1, direction).save(path)
    return log, path


@pytest.fixture(scope="session")
def short_recording(tmp_path_factory) -> tuple[Path, Path]:
    """Two minutes of middle-density traffic and its straight transitions."""
    return record_dataset(tmp_path_factory.mktemp("rl-short"), 2.0, 5, "middle", "straight")


@pytest.fixture(scope="session")
def short_log(short_recording) -> Path:
    return short_recording[0]


@pytest.fixture(scope="session")
def straight_dataset(short_recording) -> Path:
    return short_recording[1]
