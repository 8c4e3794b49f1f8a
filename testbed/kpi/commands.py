"""CLI: ``ldt kpi check RUN_DIR [--requirements FILE...] [--format table|json|csv]`` and ``ldt kpi list``."""

from __future__ import annotations

import argparse
import sys

from testbed.errors import UserError


def register(groups: argparse._SubParsersAction) -> None:
    kpi = groups.add_parser("kpi", help="KPI conformance of a run against 3GPP requirement tables",
                            description="Check what a run measured against the requirement sets in kpi/ "
                            "(TR 22.886 SSMS, TR 22.874 model transfer, TS 22.261 model download, the control loop).")
    sub = kpi.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(kpi))
    sub.required = True
    chk = sub.add_parser("check", help="verdict per KPI; exit 0 all measured pass, 1 any fails, 2 bad input",
                         description="Per KPI: requirement, measured (min, mean, p50, p99, max, samples), verdict "
                         "(pass / fail / not measured) and the reason. A range is judged at its strict end and "
                         "reported against both. A KPI that was not measured is never a pass.")
    chk.add_argument("run_dir")
    chk.add_argument("--requirements", nargs="+", default=[], metavar="FILE",
                     help="extra requirement sets (YAML); a row whose id a shipped set has replaces it")
    chk.add_argument("--only", nargs="+", default=[], metavar="SET", help="only these sets (names)")
    chk.add_argument("--format", choices=("table", "json", "csv"), default="table")
    chk.set_defaults(handler=cmd_check)
    lst = sub.add_parser("list", help="the requirement sets and their rows")
    lst.set_defaults(handler=cmd_list)


def requirement_sets(extra: list[str], only: list[str]):
    from dataclasses import replace

    from testbed.kpi.requirements import load_requirement_set, shipped_sets

    sets = shipped_sets()
    for path in extra:
        user = load_requirement_set(path)
        ids = {r.id for r in user.requirements}
        sets = [replace(s, requirements=tuple(r for r in s.requirements if r.id not in ids)) for s in sets]
        sets = [s for s in sets if s.requirements] + [user]
    if only:
        known = {s.name for s in sets}
        unknown = set(only) - known
        if unknown:
            raise UserError(f"--only {sorted(unknown)}: no such set; known: {', '.join(sorted(known))}")
        sets = [s for s in sets if s.name in only]
    return sets


def evaluate(run_dir, extra: list[str] = (), only: list[str] = ()):
    """(verdicts, consistency rows) of a run folder against the requirement sets."""
    from testbed.kpi.check import check, consistency
    from testbed.kpi.measure import measure_run

    sets = requirement_sets(list(extra), list(only))
    return check(sets, measure_run(run_dir)), [c for s in sets for c in consistency(s)]


def run_check(run_dir: str, extra: list[str] = (), only: list[str] = (), fmt: str = "table") -> tuple[str, int]:
    from testbed.kpi.check import exit_code, format_csv, format_json, format_table

    verdicts, cons = evaluate(run_dir, extra, only)
    text = {"table": lambda: format_table(verdicts, cons), "json": lambda: format_json(verdicts, cons),
            "csv": lambda: format_csv(verdicts)}[fmt]()
    return text, exit_code(verdicts)


def cmd_check(args: argparse.Namespace) -> int:
    text, code = run_check(args.run_dir, args.requirements, args.only, args.format)
    sys.stdout.write(text if text.endswith("\n") else text + "\n")
    return code


def cmd_list(args: argparse.Namespace) -> int:
    from testbed.kpi.requirements import shipped_sets

    for s in shipped_sets():
        print(f"{s.name}: {s.title}\n  source: {s.source['document']} ({s.source['version']}), {s.source['clause']}")
        for r in s.requirements:
            print(f"  {r.id:<24} {r.kpi:<26} {r.text():<22} on {r.statistic}")
    return 0


def register_report(groups: argparse._SubParsersAction) -> None:
    rep = groups.add_parser("report", help="self-contained HTML report of a run (and CSV files of every table)",
                            description="Write index.html (plots embedded, no network needed) and CSV files: the "
                            "verdict table, CP latency CDF and time series against distance, PDR and data rate over "
                            "time, the download timeline, driving results (--experiment), inference timing.")
    rep.add_argument("run_dir")
    rep.add_argument("--out", help="output folder (default reports/<run folder name>)")
    rep.add_argument("--experiment", help="an ldt experiment hil output folder for the driving results")
    rep.set_defaults(handler=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from testbed.kpi.report import write_report

    out = Path(args.out) if args.out else Path("reports") / Path(args.run_dir).resolve().name
    path = write_report(args.run_dir, out, args.experiment)
    print(f"report: {path}")
    return 0
