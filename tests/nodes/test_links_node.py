"""The links process writes ``link_timing`` at its stop, from the closed packet logs of its links."""

from __future__ import annotations

import logging
import math
import socket
import struct
from types import SimpleNamespace

from testbed.net.reactor import Reactor
from testbed.net.runtime import LinkRelay
from testbed.nodes.links_relays import write_timing
from testbed.runs import schema as S
from testbed.runs.tables import read_table
from tests.net.conftest import make_profile
from tests.waiting import wait_until

LOCAL = ("127.0.0.1", 0)


def test_link_timing_rows_of_every_link_that_carried_traffic(tmp_path, caplog) -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(LOCAL)
    reactor = Reactor()
    links = {name: LinkRelay(make_profile(delay={"base_ms": 2.0}), udp=[(LOCAL, sink.getsockname())],
                             log_path=tmp_path / f"{name}.parquet", reactor=reactor)
             for name in ("cav-1.wifi", "cav-1.mmwave", "cav-2.wifi")}
    try:
        for relay in links.values():
            relay.start()
        reactor.start(name="test-links")
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(30):
            sender.sendto(struct.pack("<I", i), links["cav-1.wifi"].udp_addresses[0])
        sender.close()
        wait_until(lambda: links["cav-1.wifi"].counters()["up"]["delivered"]["packets"] == 30, 10.0,
                   "30 datagrams through cav-1.wifi")
    finally:
        LinkRelay.stop_all(links.values(), drain_s=0.5)
        reactor.close()
        sink.close()
    (tmp_path / "cav-2.wifi.parquet").unlink()  # a log that cannot be read: that link is left out, not guessed

    ctx = SimpleNamespace(run_dir=tmp_path / "run", id="links", log=logging.getLogger("test-links"))
    with caplog.at_level(logging.WARNING):
        write_timing(ctx, links)
    assert any("cav-2.wifi" in r.getMessage() for r in caplog.records)
    df = S.TABLES[S.LINK_TIMING].typed(read_table(ctx.run_dir, S.LINK_TIMING))
    # cav-1.mmwave carried nothing: no row; cav-2.wifi's log is gone: no row
    assert df[S.LINK].tolist() == ["cav-1.wifi"] and df[S.NODE].tolist() == ["links"]
    row = df.iloc[0]
    assert (row[S.DIRECTION], row[S.TRANSPORT], row[S.PACKETS], row[S.DELIVERED]) == ("up", "udp", 30, 30)
    assert (row[S.EMULATED_DROPS], row[S.KERNEL_DROPS], row[S.SEND_ERRORS]) == (0, 0, 0)
    assert row[S.ERR_MAX_MS] >= row[S.ERR_P99_MS] >= row[S.ERR_P50_MS] >= 0 and not math.isnan(row[S.ERR_MAX_MS])
    assert row[S.LATE_AFTER_MS] == 0.3
