"""A node freezes what it built before its work out of the garbage collector, and times the passes.

In a default run on a loaded host a full collection stopped the CAV for 319 ms inside its Wi-Fi
capacity probe (the probe measured 24.4 Mbps where the trace's 1 s windows held 25.8-35.1); the
world 123 and 157 ms, the RSU 83 ms. With its start-up objects frozen no node had a full pass."""

from __future__ import annotations

import gc

from testbed.nodes.runtime import GcWatch


def test_a_frozen_heap_is_not_walked_by_a_full_collection():
    kept = [{"i": i} for i in range(50_000)]  # what a node builds before its work: lives for the run
    watch = GcWatch()
    try:
        gc.collect()
        walked_before = len(gc.get_objects(generation=2))
        frozen = watch.freeze()
        assert frozen >= len(kept)
        assert len(gc.get_objects(generation=2)) < walked_before - len(kept)
    finally:
        gc.unfreeze()
        watch.close()


def test_every_pass_is_counted_by_its_generation():
    watch = GcWatch()
    try:
        gc.collect(0)
        gc.collect(2)
        gc.collect(2)
        assert watch.count[0] >= 1 and watch.count[2] >= 2
        assert watch.longest_ms[2] > 0 and watch.total_ms[2] >= watch.longest_ms[2]
        assert "generation 2: " in watch.summary() and "objects frozen" in watch.summary()
    finally:
        watch.close()
    n = watch.count[2]
    gc.collect(2)
    assert watch.count[2] == n  # closed: no longer called
