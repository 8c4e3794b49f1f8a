"""How often CP comes back after the RSU was frozen: ``test_cp_comes_back_after_the_rsu_was_frozen``'s
scenario, run N times (issue 16, defect 8; the figures are in docs/nodes.md).

    python3 -m tests.nodes.freeze_repro N OUT      # from the repository root; OUT/tryK are the runs

One JSON line per try (whether CP came back after the SIGCONT, how long after it, when the RSU was
ready again after its re-execution), then ``CP came back in k of N tries``. Real time: ~40 s a try.
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
from pathlib import Path

from testbed.nodes.orchestrator import run_scenario
from testbed.runs.scenario import parse_scenario
from testbed.runs.tables import read_table

#: the CAV enters the 30 m Wi-Fi range ~3.5 s in and is still inside at the end (10 km/h); the RSU is
#: frozen (SIGSTOP) from 6 s to 11 s, past its sessions' 1 s lease
FROZEN_RSU = {
    "name": "frozen-rsu", "seed": 3, "duration_s": 20.0, "warmup_s": 5.0,
    "rsus": [{"id": "rsu-1", "intersection": 1, "density": "low"}],
    "cavs": [{"id": "cav-1", "rsu": "rsu-1", "depart_s": 0.0, "start_before_m": 26.0, "speed_kmh": 10.0}],
    "cp": {"probe_seconds": 0.0},
    "faults": [{"kind": "stall", "at_s": 6.0, "node": "rsu-1", "duration_s": 5.0}],
}


def one_try(out: Path) -> dict:
    """One run of :data:`FROZEN_RSU` into ``out``: what came back after the SIGCONT."""
    res = run_scenario(parse_scenario(FROZEN_RSU, source="freeze_repro"), out, progress=False)
    meta = json.loads((out / "run.json").read_text())
    cont = next(f["t_ns"] for f in meta["faults_fired"] if f["kind"] == "stall" and not f["on"])
    rx = read_table(out, "cp_rx")
    after = rx[rx["recv_ns"] > cont] if len(rx) else rx
    ready = [r["ready_ns"] for r in meta.get("restarts", []) if r.get("ready_ns")]
    return {"status": res.status, "cp_back": bool(len(after)), "messages_after": int(len(after)),
            "first_cp_after_sigcont_s": (after["recv_ns"].min() - cont) / 1e9 if len(after) else None,
            "ready_after_sigcont_s": (ready[0] - cont) / 1e9 if ready else None}


def main(argv: list[str]) -> int:
    n, out = int(argv[0]), Path(argv[1])
    tries = []
    for i in range(n):
        d = out / f"try{i}"
        shutil.rmtree(d, ignore_errors=True)
        tries.append(one_try(d))
        print(json.dumps({"try": i, **tries[-1]}), flush=True)
        shutil.rmtree(d / "store", ignore_errors=True)  # the bundles: 0.6 MB a try
    back = sum(t["cp_back"] for t in tries)
    print(f"CP came back in {back} of {n} tries")
    for key in ("ready_after_sigcont_s", "first_cp_after_sigcont_s"):
        v = [t[key] for t in tries if t[key] is not None]
        if v:
            print(f"{key}: min {min(v):.2f} median {statistics.median(v):.2f} max {max(v):.2f} ({len(v)} tries)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
