"""CLI: ``ldt experiment hil`` (the paper's 180-test HiL matrix) in the fast mode."""

from __future__ import annotations

import argparse
import sys

from testbed.errors import UserError


def register(groups: argparse._SubParsersAction) -> None:
    exp = groups.add_parser("experiment", help="the paper's experiment matrix (closed-loop passes)",
                            description="Closed-loop passes of an ego through the local driving range, local agents "
                            "against the conventional planner.")
    sub = exp.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(exp))
    sub.required = True
    hil = sub.add_parser("hil", help="routes x densities x agents x runs (fast mode: no network), resumable",
                         description="The paper's HiL matrix: 2 routes x 3 densities x 3 agents x 10 runs = 180 "
                         "tests. Fast mode: the SUMO twin without the network, faster than real time; every output "
                         "says so. Resumable: rerun with the same options and --out to continue.")
    hil.add_argument("--routes", default="1,2", help="route numbers (default 1,2)")
    hil.add_argument("--densities", default="low,middle,high", help="default low,middle,high")
    hil.add_argument("--agents", default="local1,local2,conventional", help="default local1,local2,conventional")
    hil.add_argument("--runs", type=int, default=10, help="runs per (route, density, agent) (default 10)")
    hil.add_argument("--seed", type=int, default=0, help="traffic seed of every cell (default 0)")
    hil.add_argument("--workers", type=int, default=2, help="worker processes, one cell each (default 2)")
    hil.add_argument("--quick", action="store_true", help="route 1, low density, local1 and conventional, 2 runs")
    hil.add_argument("--out", default="runs/hil", help="output folder (default runs/hil)")
    hil.add_argument("--no-progress", action="store_true")
    hil.set_defaults(handler=cmd_hil)


def _list(text: str, cast=str) -> tuple:
    try:
        return tuple(cast(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{text!r}: expected a comma-separated list") from None


def cmd_hil(args: argparse.Namespace) -> int:
    from testbed.drive.experiment import MODE, MatrixSpec, format_summary, run_matrix, summarize

    if args.quick:
        spec = MatrixSpec(routes=(1,), densities=("low",), agents=("local1", "conventional"), runs=2, seed=args.seed)
    else:
        spec = MatrixSpec(routes=_list(args.routes, int), densities=_list(args.densities), agents=_list(args.agents),
                          runs=args.runs, seed=args.seed)
    print(f"{spec.n_tests} tests, mode: {MODE}", file=sys.stderr)
    df = run_matrix(spec, args.out, workers=args.workers, progress=not args.no_progress)
    print(format_summary(summarize(df)))
    print(f"results: {args.out}/results.csv, summary.csv, fig-route-*.png ({len(df)} tests)")
    return 0
