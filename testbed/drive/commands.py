"""CLI: ``ldt experiment hil`` (the paper's 180-test HiL matrix) and ``ldt experiment poc`` (its 9 field tests)."""

from __future__ import annotations

import argparse
import sys

from testbed.errors import UserError


def _common(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--seed", type=int, default=1000,
                   help="world (traffic) seed of every cell, >= 1000: seeds below are training's (default 1000)")
    p.add_argument("--workers", type=int, default=None,
                   help="tests (networked) or cells (fast) side by side (default: networked 1, fast 2)")
    p.add_argument("--base", default=None, help="networked: base scenario of a test (default: experiment-pass)")
    p.add_argument("--max-pass-s", type=float, default=None,
                   help="networked: a pass longer than this times out (default: the base scenario's, 60 s)")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--executor", default="local", choices=("local", "ray"),
                   help="where the tests run: here, --workers side by side (default), or as Ray tasks (a local Ray "
                   "instance, or the cluster at --address; needs the cluster extra). Either finishes a matrix the "
                   "other started")
    p.add_argument("--address", default=None, help="ray: the Ray cluster (e.g. ray://head:10001, auto)")
    p.add_argument("--storage", default=None, metavar="DIR",
                   help="ray, networked: a folder every host shares; the run folders stay there (default: they "
                   "come back into OUT/runs)")
    p.add_argument("--cpus-per-test", type=float, default=None,
                   help="ray, networked: the CPUs a test reserves (default 7, one per process of the test, at most "
                   "a node's)")


def register(groups: argparse._SubParsersAction) -> None:
    exp = groups.add_parser("experiment", help="the paper's experiment matrix (closed-loop passes)",
                            description="Closed-loop passes of an ego through the local driving range, local agents "
                            "against the conventional planner.")
    sub = exp.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(exp))
    sub.required = True
    exp.set_defaults(extra="run")  # the nodes, the agents and the twin (testbed/extras.py)
    hil = sub.add_parser("hil", help="routes x densities x agents x runs, real time over the links (or --mode fast)",
                         description="The paper's HiL matrix: 2 routes x 3 densities x 3 agents x 10 runs = 180 "
                         "tests. Networked (default): each test is a real-time ldt run of one pass, CP and the agent "
                         "download across the emulated links, about 30 s each. Fast (--mode fast): the SUMO twin "
                         "without the network, faster than real time. Every output says which. Resumable: rerun "
                         "with the same options and --out to continue.")
    hil.add_argument("--mode", default="networked", choices=("networked", "fast"))
    hil.add_argument("--routes", default="1,2", help="route numbers (default 1,2)")
    hil.add_argument("--densities", default="low,middle,high", help="default low,middle,high")
    hil.add_argument("--agents", default="local1,local2,conventional", help="default local1,local2,conventional")
    hil.add_argument("--runs", type=int, default=10, help="runs per (route, density, agent) (default 10)")
    _agent_arg(hil, "a bundle or (fast) a folder of bundles (one per training seed, e.g. ldt agents train's runs "
               "folder): every seed runs the matrix (networked: each test's RSU serves its seed's bundle)")
    hil.add_argument("--traffic", default="reactive", choices=("reactive", "replay"),
                     help="SUMO's reactive drivers (default) or the paper's HiL: a recorded RSU object log "
                     "(the cached recording of the world seed) replayed around the ego, non-reactive")
    hil.add_argument("--twin-variant", default=None, metavar="VARIANT",
                     help="fast: every route's twin is its labelled variant profile intersection-N.VARIANT (e.g. "
                     "parked-long: the parent's car at #1 stands 60-300 s) instead of the standard one")
    _range_arg(hil)
    _route_arg(hil)
    _twin_arg(hil)
    hil.add_argument("--quick", action="store_true",
                     help="route 1, low density, local1 and conventional, 1 run (networked) or 2 runs (fast)")
    _common(hil, "runs/hil")
    hil.set_defaults(handler=cmd_hil)
    poc = sub.add_parser("poc", help="the paper's 9 PoC field tests: route 1 x 3 densities x 3 agents, networked",
                         description="The paper's proof-of-concept field trial as 9 networked tests: route #1, low / "
                         "middle / high density, local #1, local #2 and the conventional planner, one run each, over "
                         "the link profiles calibrated to the field test (wifi-5ghz, mmwave-60ghz: the base "
                         "scenario's links). Resumable.")
    _agent_arg(poc, "a bundle, which the test's RSU serves, in place of the shipped one")
    _range_arg(poc)
    _route_arg(poc)
    _twin_arg(poc)
    _common(poc, "runs/poc")
    poc.set_defaults(handler=cmd_poc)


def _agent_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--agent", action="append", default=[], metavar="NAME=PATH",
                   help=f"local agent NAME (local1, local2) from PATH, {what}; repeatable")


def _agent_paths(items: list[str]) -> tuple[tuple[str, str], ...]:
    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise UserError(f"--agent {item!r}: expected NAME=PATH, e.g. local1=runs/agents/i1")
        out.append((name.strip(), path.strip()))
    return tuple(out)


def _range_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--range-reference", default="centre", choices=("centre", "rsu"),
                   help="centre of the 15 m local driving range: the junction centre (default; the paper's range "
                   "covers the intersection) or the RSU (the setting before 2026-12-21)")


def _route_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--route", action="append", default=[], metavar="N=APPROACH-MOVEMENT",
                   help="drive route N's twin on this approach and movement instead of the paper's right turn, e.g. "
                   "1=W2C-left (a bad key is refused with the twin's routes); repeatable; a bare APPROACH-MOVEMENT "
                   "applies to route 1")


def _twin_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--twin", action="append", default=[], metavar="N=DIR",
                   help="run route N in a twin folder of your own (ldt twin import) instead of its shipped "
                   "intersection, e.g. 1=./mytwin; repeatable; a bare DIR applies to route 1; with --route N=... "
                   "for its approach and movement")


def _twin_dirs(items: list[str]) -> tuple[tuple[int, str], ...]:
    out = []
    for item in items:
        number, sep, folder = item.partition("=")
        if not sep:
            number, folder = "1", item
        if not number.strip().isdigit() or not folder.strip():
            raise UserError(f"--twin {item!r}: expected N=DIR, e.g. 1=./mytwin")
        out.append((int(number), folder.strip()))
    return tuple(out)


def _route_keys(items: list[str]) -> tuple[tuple[int, str], ...]:
    out = []
    for item in items:
        number, sep, key = item.partition("=")
        if not sep:
            number, key = "1", item
        if not number.strip().isdigit() or not key.strip():
            raise UserError(f"--route {item!r}: expected N=APPROACH-MOVEMENT, e.g. 1=W2C-left")
        out.append((int(number), key.strip()))
    return tuple(out)


def _list(text: str, cast=str) -> tuple:
    try:
        return tuple(cast(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{text!r}: expected a comma-separated list") from None


def _run(spec, args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import pandas as pd

    from testbed.drive.experiment import MODES, format_summary, run_matrix

    print(f"{spec.n_tests} tests per training seed of each local agent, mode: {MODES[spec.mode]}", file=sys.stderr)
    df = run_matrix(spec, args.out, workers=args.workers, progress=not args.no_progress, executor=args.executor,
                    address=args.address, storage=args.storage, cpus_per_test=args.cpus_per_test)
    out = Path(args.out)
    summary = pd.read_csv(out / "summary.csv") if (out / "summary.csv").stat().st_size > 1 else pd.DataFrame()
    verdict = json.loads((out / "verdict.json").read_text(encoding="utf-8"))
    meta = json.loads((out / "matrix.json").read_text(encoding="utf-8"))
    print(format_summary(summary, verdict))
    print(f"world seed {spec.seed}; duplicate starts removed: {meta.get('duplicates_removed', 0)}"
          + (f"; fewer distinct starts than runs in {meta['fewer_distinct_starts']}"
             if meta.get("fewer_distinct_starts") else ""))
    print(f"results: {args.out}/results.csv, summary.csv, power.csv, verdict.json, fig-route-*.png ({len(df)} tests)")
    return 0


def cmd_hil(args: argparse.Namespace) -> int:
    from testbed.drive.experiment import MatrixSpec

    extra = {"base": args.base, "max_pass_s": args.max_pass_s} if args.mode == "networked" else {}
    if args.mode == "fast" and (args.base or args.max_pass_s):
        raise UserError("--base and --max-pass-s apply to the networked mode only")
    if args.quick:
        spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"),
                          runs=1 if args.mode == "networked" else 2, seed=args.seed, mode=args.mode,
                          agent_paths=_agent_paths(args.agent), traffic=args.traffic,
                          twin_variant=args.twin_variant, route_keys=_route_keys(args.route),
                          twins=_twin_dirs(args.twin), range_reference=args.range_reference, **extra)
    else:
        spec = MatrixSpec(routes=_list(args.routes, int), densities=_list(args.densities), agents=_list(args.agents),
                          runs=args.runs, seed=args.seed, mode=args.mode, agent_paths=_agent_paths(args.agent),
                          traffic=args.traffic, twin_variant=args.twin_variant, route_keys=_route_keys(args.route),
                          twins=_twin_dirs(args.twin), range_reference=args.range_reference, **extra)
    return _run(spec, args)


def cmd_poc(args: argparse.Namespace) -> int:
    from testbed.drive.experiment import POC, MatrixSpec

    spec = MatrixSpec(mode="networked", experiment="poc", seed=args.seed, base=args.base, max_pass_s=args.max_pass_s,
                      agent_paths=_agent_paths(args.agent), route_keys=_route_keys(args.route),
                      twins=_twin_dirs(args.twin), range_reference=args.range_reference, **POC)
    return _run(spec, args)
