"""CLI: ``ldt kpi check RUN_DIR [--requirements FILE...] [--format table|json|csv] [--table verdicts|emulator]``
and ``ldt kpi list``."""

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
    chk = sub.add_parser("check", help="verdict per KPI; exit 0 every row measured and passing, 1 a row fails or "
                         "was not measured, 2 bad input or an incomplete run, 3 no row fails but one is at risk or "
                         "void (the emulator's own error decided it)",
                         description="Per KPI: requirement, measured (min, mean, p50, p99, max, samples), verdict "
                         "(pass / fail / at risk / void / not shown / not measured / not applicable) and the reason. A "
                         "range is judged at its strict end and reported against both. A row that applies and was "
                         "not measured or not shown is never a pass: exit 1. The emulator's own timing error per "
                         "link (the run's link_timing table) is listed after the verdicts; a latency verdict whose "
                         "margin is smaller than that error is at risk, one whose error reaches the threshold void, "
                         "a reliability the emulator's own packet losses could flip at risk: exit 3 when no row "
                         "fails outright. A run folder "
                         "that does not hold the whole run (run.json failed, interrupted or still running, its "
                         "orchestrator died, no run.json, a table the plan implies is missing) is refused with "
                         "exit 2 and one line saying what is missing, unless --allow-incomplete is given.")
    chk.add_argument("run_dir")
    chk.add_argument("--allow-incomplete", action="store_true",
                     help="judge an incomplete run on what it holds (the output says it is incomplete)")
    chk.add_argument("--requirements", nargs="+", default=[], metavar="FILE",
                     help="extra requirement sets (YAML); a row whose id a shipped set has replaces it")
    chk.add_argument("--only", nargs="+", default=[], metavar="SET", help="only these sets (names)")
    chk.add_argument("--format", choices=("table", "json", "csv"), default="table")
    chk.add_argument("--table", choices=("verdicts", "emulator"), default="verdicts",
                     help="with --format csv: the verdict rows (default) or the emulator's error per link (the "
                     "table and JSON formats carry both)")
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
            raise UserError(f"--only {' '.join(sorted(unknown))}: no such set; known: {', '.join(sorted(known))}")
        sets = [s for s in sets if s.name in only]
    return sets


def evaluate(run_dir, extra: list[str] = (), only: list[str] = ()):
    """(verdicts, consistency rows) of a run folder (a path or an opened ``RunFolder``) against the requirement
    sets: what the folder holds, complete or not (``run_check`` refuses an incomplete run)."""
    from testbed.kpi.check import check, consistency, run_context
    from testbed.kpi.measure import measure_run
    from testbed.runs.reader import RunFolder, open_run

    run = run_dir if isinstance(run_dir, RunFolder) else open_run(run_dir)
    sets = requirement_sets(list(extra), list(only))
    return check(sets, measure_run(run), run_context(run.path)), [c for s in sets for c in consistency(s)]


class IncompleteRun(UserError):
    """The run folder does not hold the whole run (exit 2): the message names what is missing, in one line."""


def _checked(run_dir: str, extra: list[str], only: list[str], fmt: str,
             allow_incomplete: bool, table: str = "verdicts") -> tuple[str, int, str]:
    """(output, exit code, the incomplete run's one line or '')."""
    import json

    from testbed.kpi.check import exit_code, format_csv, format_emulator_csv, format_json, format_table
    from testbed.runs.measure import emulator_error
    from testbed.runs.reader import open_run

    run = open_run(run_dir)
    done = run.completeness()
    line = "" if done.complete else " ".join(done.line(run_dir).split())  # one line, whatever run.json's error holds
    if line and not allow_incomplete:
        raise IncompleteRun(f"{line} (--allow-incomplete judges what is there)")
    verdicts, cons = evaluate(run, extra, only)
    emulator = emulator_error(run)
    code = exit_code(verdicts)  # a row not measured is never a silent pass: 1
    if fmt == "json":
        data = json.loads(format_json(verdicts, cons, emulator))
        data |= {"exit_code": code, "complete": done.complete, "run_status": done.status,
                 "incomplete": list(done.missing)}
        return json.dumps(data, indent=1), code, line
    if fmt == "csv":
        return (format_emulator_csv(emulator) if table == "emulator" else format_csv(verdicts)), code, line
    text = format_table(verdicts, cons, emulator)
    return (f"INCOMPLETE RUN, judged on what it holds: {line}\n\n{text}" if line else text), code, line


def run_check(run_dir: str, extra: list[str] = (), only: list[str] = (), fmt: str = "table",
              allow_incomplete: bool = False, table: str = "verdicts") -> tuple[str, int]:
    """The check's output and exit code (0 every row that applies passes cleanly; 1 a row fails, is not shown
    or was not measured; 3 none of those, but a row is at risk or void). An incomplete run raises
    ``IncompleteRun`` (exit 2) unless ``allow_incomplete``: then it is judged on what it holds and the output
    says so (the table's first line, the JSON's ``complete`` and ``incomplete``; for CSV, ``ldt kpi check``
    says it on stderr). ``table``: for CSV, the verdict rows or the emulator's error per link."""
    text, code, _ = _checked(run_dir, list(extra), list(only), fmt, allow_incomplete, table)
    return text, code


def cmd_check(args: argparse.Namespace) -> int:
    text, code, line = _checked(args.run_dir, args.requirements, args.only, args.format, args.allow_incomplete,
                                args.table)
    if line and args.format == "csv":  # the CSV stays a table: the note goes to stderr
        print(f"ldt: note: {line}", file=sys.stderr)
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
    path = write_report(args.run_dir, out, args.experiment, progress=True)
    print(f"report: {path}")
    return 0
