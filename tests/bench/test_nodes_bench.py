"""The V2I services against the configured links (issue 5's fidelity targets); not in CI.

Run: python3 -m pytest -m bench tests/bench/test_nodes_bench.py -s
(the same as ``ldt node bench --cavs 1 --downloads 1``, with the targets asserted, with issue 17's
security on and off: the targets hold with it on).
"""

from __future__ import annotations

import pytest

from testbed.nodes.bench import format_table, run_bench

pytestmark = pytest.mark.bench


@pytest.fixture(scope="module")
def single():
    result = run_bench(cav_counts=(1,), object_counts=(1, 50), seconds=10.0, download_counts=(1,),
                       transports=("tcp", "direct", "raw"))
    print(format_table(result))
    return result


@pytest.mark.parametrize("mode", ["on", "off"])
def test_cp_latency_within_half_a_millisecond_of_the_link_at_p50(single, mode):
    for row in (r for r in single["cp"] if r["security"] == mode):
        assert row["latency_p50_ms"] - row["link_delay_p50_ms"] <= 0.5, row


@pytest.mark.parametrize("mode", ["on", "off"])
def test_download_within_ten_percent_of_size_over_rate_plus_delay(single, mode):
    (tcp,) = [d for d in single["downloads"] if d["transport"] == "tcp" and d["security"] == mode]
    assert tcp["ok"] == 1
    # rate: what the link's capacity trace offered during this download (a blockage in the
    # mmWave trace lowers it for 250-450 ms twice per 5 s); the mean-rate figure is printed beside it
    assert tcp["x_window_max"] <= 1.10, tcp
