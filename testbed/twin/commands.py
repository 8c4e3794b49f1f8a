"""``ldt twin ...``: record human driving at an intersection, load and show object logs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from testbed.errors import UserError
from testbed.twin.folder import TWIN_PROFILE, add_twin_option, args_twin, is_twin_folder


def intersection_arg(text: str) -> int | str:
    """``--intersection`` of ``twin record``: a shipped intersection's number, or a twin profile's name
    (``intersection-1.parked-long``: a variant has no number of its own, and its recording is the data of
    that labelled scenario); a name is checked when the command runs, with the profiles listed."""
    text = text.strip()
    if text.isdigit():
        return int(text)
    if not text:
        raise argparse.ArgumentTypeError("expected a number or a twin profile's name")
    return text


def register(groups: argparse._SubParsersAction) -> None:
    twin = groups.add_parser("twin", help="local digital twin: record traffic (SUMO), load and show object logs",
                             description="The local digital twin: SUMO intersections, RSU perception, object logs.")
    sub = twin.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(twin))
    sub.required = True
    twin.set_defaults(extra="twin")  # SUMO (testbed/extras.py); `twin load` needs only the core

    rec = sub.add_parser("record", help="record RSU-perceived traffic to Parquet or CSV",
                         description="Run an intersection's SUMO twin at 10 Hz, perceive it as its RSU does "
                         "and write one row per object per frame.")
    rec.add_argument("--intersection", type=intersection_arg, metavar="N|PROFILE",
                     help="a shipped intersection's number (1, 2) or a twin profile's name, e.g. a variant such as "
                     "intersection-1.parked-long (profiles/twin/NAME.yaml)")
    add_twin_option(rec)
    rec.add_argument("--density", default="mixed", choices=("low", "middle", "high", "mixed"),
                     help="traffic density class (objects in the intersection area: <3, 3-6, >6; mixed cycles them)")
    rec.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    rec.add_argument("--seed", type=int, default=0, help="seed of traffic and perception (default 0)")
    rec.add_argument("--out", required=True, help="output file (.parquet or .csv)")
    rec.add_argument("--format", choices=("parquet", "csv"), help="override the format the suffix implies")
    rec.add_argument("--mcap", metavar="FILE", help="also an MCAP file: per frame the ground truth and the RSU's "
                     "objects as ROS 2 messages (Foxglove, rosbags read it; needs the run extra)")
    rec.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo",
                     help="SUMO binding (default libsumo)")
    rec.add_argument("--json", action="store_true", help="print the summary as JSON")
    rec.set_defaults(handler=cmd_record)

    load = sub.add_parser("load", help="validate an object log (simulated or from a real RSU) and summarise it",
                          description="Load an object log in the twin's schema (CSV or Parquet), check columns, "
                          "units and time order, and print a summary.")
    load.add_argument("file")
    load.add_argument("--intersection", type=int, choices=(1, 2),
                      help="check the log against this twin's lanes (default: the one its metadata names)")
    add_twin_option(load)
    load.add_argument("--json", action="store_true")
    load.set_defaults(handler=cmd_load, extra=None)

    conv = sub.add_parser("convert", help="convert a trajectory dataset (inD/rounD, INTERACTION, any CSV) to a log",
                          description="Convert a trajectory file into the twin's log schema at 10 Hz: a column "
                          "map, units, the frame rate, image axes, rotation and translation into the RSU frame, "
                          "classes. With --intersection the result must pass that twin's data-fit checks.")
    conv.add_argument("file")
    conv.add_argument("--out", required=True, help="output log (.parquet or .csv)")
    conv.add_argument("--preset", choices=("levelx", "interaction"),
                      help="levelx: inD/rounD *_tracks.csv (+ *_tracksMeta.csv), 25 Hz, degrees; interaction: "
                      "the INTERACTION dataset's CSV, ms, 10 Hz")
    conv.add_argument("--meta", help="levelx: the tracksMeta file (default: beside FILE)")
    conv.add_argument("--columns", help="NAME=COLUMN,... for group, track_id, t, frame, x, y, yaw, v, vx, vy, "
                      "length, width, category (laid over the preset's)")
    conv.add_argument("--units", choices=("m", "cm", "mm"), help="positions, lengths, widths (default m)")
    conv.add_argument("--speed-units", choices=("mps", "kmh", "cmps", "mmps"), help="v, vx, vy (default mps)")
    conv.add_argument("--time-units", choices=("s", "ms"), help="the time column (default s)")
    conv.add_argument("--heading-units", choices=("rad", "deg"), help="the heading column (default rad)")
    conv.add_argument("--rate", type=float, help="the file's frame rate, Hz: times the frames when there is no "
                      "time column")
    conv.add_argument("--axes", choices=("xy", "image"), help="image: y points down (flipped); default xy")
    conv.add_argument("--rotate-deg", type=float, help="rotate counter-clockwise into the RSU frame")
    conv.add_argument("--translate", help="DX,DY metres, after the rotation")
    conv.add_argument("--centre", help="X,Y: the junction centre in the file's frame, put on the twin's "
                      "(needs --intersection)")
    conv.add_argument("--classes", help="CLASS=CATEGORY,... on top of the built-in class names")
    conv.add_argument("--delimiter", help="the CSV's separator (default ,)")
    conv.add_argument("--intersection", type=int, choices=(1, 2),
                      help="the twin: its classifier thresholds and junction; the result must fit it")
    add_twin_option(conv)
    conv.add_argument("--json", action="store_true")
    conv.set_defaults(handler=cmd_convert, extra=None)

    align = sub.add_parser("align", help="fit the rotation, translation and mirror that put a log on a twin's lanes",
                           description="Fit a rigid transform (rotation, translation, optional mirror) of a log's "
                           "moving vehicle tracks onto the twin's lanes; report the residual and the ldt twin "
                           "convert options that apply it, and with --out write the moved log.")
    align.add_argument("file")
    align.add_argument("--intersection", type=int, choices=(1, 2), help="the twin (a shipped one's number)")
    add_twin_option(align)
    align.add_argument("--no-mirror", action="store_true", help="do not try the mirrored (y-flipped) log")
    align.add_argument("--out", help="write the aligned log here (.parquet or .csv)")
    align.add_argument("--json", action="store_true")
    align.set_defaults(handler=cmd_align)

    show = sub.add_parser("show", help="render a top view of a few seconds of a log to PNG",
                          description="Top view: road geometry, objects as oriented boxes coloured by class "
                          "and movement, the RSU and its range.")
    show.add_argument("file")
    show.add_argument("--out", help="PNG path (default: FILE with .png)")
    show.add_argument("--intersection", type=int, choices=(1, 2),
                      help="draw this intersection's roads (default: the one the log's metadata names)")
    add_twin_option(show)
    show.add_argument("--t-start", type=float, help="first second to show (default: the busiest stretch)")
    show.add_argument("--seconds", type=float, default=3.0)
    show.set_defaults(handler=cmd_show)

    imp = sub.add_parser("import", help="a twin of your own intersection from OpenStreetMap, OpenDRIVE or a SUMO net",
                         description="Import a map through netconvert into a twin folder (the network centred on "
                         "the junction, named like the shipped twins, the twin profile, the map, and what was "
                         "discovered: approaches, movements, signals, crosswalks, speed limits, traffic side). Use "
                         "the folder with --twin DIR on every twin and agents command.")
    imp.add_argument("map", metavar="MAP", help="the map: .osm / .osm.xml, .xodr or .net.xml")
    imp.add_argument("--out", required=True, help="the twin folder to write")
    imp.add_argument("--junction", help="the junction to centre on (default: the proposed one; the candidates "
                     "are listed)")
    imp.add_argument("--rsu", metavar="X,Y", help="the RSU's position, metres from the junction centre "
                     "(default: 2 m off the junction's north-east corner)")
    imp.add_argument("--rsu-height", type=float, default=5.0, help="the RSU sensor's height, m (default 5)")
    imp.add_argument("--range", type=float, default=50.0, help="the RSU sensor's range, m (default 50)")
    imp.add_argument("--traffic-side", choices=("left", "right"),
                     help="override the map's traffic side (default: from the map, else right)")
    imp.add_argument("--name", help="the twin's name (default: the folder's)")
    imp.add_argument("--calibration", default="intersection-1", metavar="PROFILE",
                     help="whose calibrated drivers, cyclists and pedestrians the twin borrows: a twin profile's "
                     "name or path, or none (SUMO's default driver); written as traffic.calibration "
                     "(default intersection-1)")
    imp.add_argument("--counts", metavar="FILE", help="demand from counts: vehicles per hour per movement and "
                     "class (YAML: counts: {S2C-right: {car: 120, bicycle: 10}, ...}); copied into the folder")
    imp.add_argument("--crop", type=float, help="keep the roads within this many metres of the junction "
                     "(default: 3 x the range, at least 200)")
    imp.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    imp.add_argument("--json", action="store_true")
    imp.set_defaults(handler=cmd_import)

    cal = sub.add_parser("calibrate", help="demand per movement and class from a real log, via SUMO's routeSampler",
                         description="Classify the log's vehicle and cyclist tracks into the twin's movements "
                         "(approach x straight/left/right), feed the counts to SUMO's routeSampler, and write the "
                         "demand file (vehicles/h per movement and class) with routeSampler's route file beside it "
                         "(OUT with .rou.xml); then drive those routes in SUMO and report the densities against "
                         "the log's.")
    cal.add_argument("file", metavar="LOG", help="object log (.parquet or .csv), fitting the twin (ldt twin load)")
    cal.add_argument("--intersection", type=int, choices=(1, 2), help="the twin (a shipped one's number)")
    add_twin_option(cal)
    cal.add_argument("--out", required=True, help="demand file to write (.yaml), e.g. DIR/demand.yaml")
    cal.add_argument("--seed", type=int, default=0, help="routeSampler's and SUMO's seed (default 0)")
    cal.add_argument("--no-check", action="store_true", help="skip the SUMO run that compares the densities")
    cal.add_argument("--record", type=float, metavar="MINUTES",
                     help="also record a copy of the twin with the written counts for MINUTES and put its "
                     "perceived densities beside the log's (like with like; the twin itself is not changed)")
    cal.add_argument("--json", action="store_true")
    cal.set_defaults(handler=cmd_calibrate)

    bench = sub.add_parser("bench", help="recording speed against real time, and its growth with simulated time",
                           description="Record mixed-density traffic for growing durations and report the "
                           "real-time factor and how the wall time grows with the simulated time.")
    bench.add_argument("--intersection", type=int, choices=(1, 2), help="default 1")
    add_twin_option(bench)
    bench.add_argument("--quick", action="store_true", help="short durations (a smoke run, not a verdict)")
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=cmd_bench)


def _twin_label(twin: str) -> str:
    """``intersection 1`` for a shipped twin, ``twin DIR`` for a twin folder's profile."""
    if twin.startswith("intersection-") and twin[len("intersection-"):].isdigit():
        return f"intersection {twin[len('intersection-'):]}"
    path = Path(twin)
    return f"twin {path.parent}" if path.name == TWIN_PROFILE else f"twin profile {twin}"


def _twin_meta(twin: str) -> dict:
    """The log metadata that names the twin: ``intersection`` (a profile name), and ``twin`` (its folder) for
    one's own, so that load and show find it again without --twin."""
    from testbed.twin.traffic import load_twin_profile

    profile = load_twin_profile(twin)
    path = Path(twin)
    return {"intersection": profile.name, **({"twin": str(path.parent.resolve())} if path.name == TWIN_PROFILE else {})}


def _meta_twin(meta: dict) -> str | None:
    """The twin a log's metadata names: its twin folder when it has one and it is still there, else its
    ``intersection`` (a shipped twin's or a profile's name)."""
    folder = meta.get("twin")
    if folder and is_twin_folder(folder):
        return str(Path(folder) / TWIN_PROFILE)
    return meta.get("intersection")


def _print_summary(title: str, info: dict) -> None:
    from rich.table import Table

    from testbed.progress import output_console

    table = Table(title=title, show_header=False)
    for key, value in info.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: {v}" for k, v in value.items())
        elif isinstance(value, float):
            value = f"{value:.4g}"
        table.add_row(str(key), str(value))
    output_console().print(table)


def cmd_record(args: argparse.Namespace) -> int:
    from testbed.twin.record import record

    out = Path(args.out)
    twin = args_twin(args)
    interrupted = False
    try:
        result = record(twin, args.density, args.minutes, args.seed, out, fmt=args.format,
                        progress=not args.json, backend=args.backend, mcap=getattr(args, "mcap", None))
    except KeyboardInterrupt as exc:
        if not exc.args:
            raise
        result, interrupted = exc.args[0], True
    info = {
        "file": str(out), "rows": result.rows, "frames": result.frames, "simulated s": result.sim_s,
        "wall s": round(result.wall_s, 2), "x real time": round(result.realtime_factor, 1),
        "density histogram (share of frames)": result.density_histogram(),
        "tracks per direction": result.summary.get("tracks_per_direction", {}),
        "tracks per category": result.summary.get("tracks_per_category", {}),
        "direction accuracy vs SUMO routes": result.accuracy.get("accuracy"),
        "complete vehicle tracks judged": result.accuracy.get("tracks"),
    }
    if args.json:
        print(json.dumps(_json_safe(info)))
    else:
        _print_summary(f"ldt twin record: {_twin_label(twin)}, {args.density}, seed {args.seed}", info)
    if interrupted:
        print(f"ldt: interrupted after {result.sim_s:.0f} simulated s; what was recorded is in {out}", file=sys.stderr)
        return 130
    return 0


def _json_safe(value):
    """NaN (a figure that could not be measured) becomes null: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and value != value:
        return None
    if hasattr(value, "item"):
        return _json_safe(value.item())
    return value


def cmd_load(args: argparse.Namespace) -> int:
    import importlib.util

    from testbed.extras import require
    from testbed.twin.fit import check_fit
    from testbed.twin.schema import load_log_with_metadata, summary

    asked = args_twin(args, required=False)
    if asked is not None:
        require("twin", "ldt twin load --intersection/--twin")  # the lanes come from the SUMO network
    df, meta = load_log_with_metadata(args.file)
    twin = asked if asked is not None else _meta_twin(meta)
    if twin is not None and importlib.util.find_spec("sumolib") is None:
        twin = None  # the core install: no network to check the lanes against (the report says so)
    fit = check_fit(df, twin, args.file)
    info = {"file": args.file, "rows": len(df), **{f"meta {k}": v for k, v in meta.items()}, **summary(df),
            "fit": {k: v for k, v in fit.to_dict().items() if k not in ("rows", "problems", "bounds")}}
    if args.json:
        print(json.dumps(info, default=str))
    else:
        _print_summary(f"ldt twin load: {args.file}", info)
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from testbed.twin.convert import convert_file, parse_pairs, parse_xy, preset_spec

    twin = args_twin(args, required=False)
    if args.centre is not None and twin is None:
        raise UserError("--centre needs --intersection or --twin: the point is put on that twin's junction centre")
    if twin is not None:
        from testbed.extras import require

        require("twin", "ldt twin convert --intersection/--twin")
    spec = preset_spec(args.preset, columns=parse_pairs(args.columns, "--columns") or None, units=args.units,
                       speed_units=args.speed_units, time_units=args.time_units, heading_units=args.heading_units,
                       rate_hz=args.rate, axes=args.axes, rotate_deg=args.rotate_deg,
                       translate=parse_xy(args.translate, "--translate"), centre=parse_xy(args.centre, "--centre"),
                       classes=parse_pairs(args.classes, "--classes") or None, delimiter=args.delimiter,
                       meta=args.meta)
    out, info = convert_file(args.file, args.out, spec, intersection=twin)
    fit = info["fit"]
    summary = {"file": str(out), "rows": info["rows"], "tracks": info["tracks"], "twin": fit["twin"],
               "frame period s": fit["frame_period_s"], "speed ratio (FD / v)": fit["speed_ratio"],
               "mean lane distance m": fit["mean_lane_distance_m"], "direction agreement": fit["direction_agreement"],
               "notes": "; ".join(fit["notes"]) or "-"}
    if args.json:
        print(json.dumps(_json_safe({"out": str(out), **info}), default=str))
    else:
        _print_summary(f"ldt twin convert: {args.file}", {k: ("-" if v is None else v) for k, v in summary.items()})
    return 0


def cmd_align(args: argparse.Namespace) -> int:
    from testbed.twin.fit import align_log, apply_alignment, check_fit
    from testbed.twin.schema import load_log_with_metadata, write_log

    out = Path(args.out) if args.out else None
    if out is not None and not out.parent.is_dir():
        raise UserError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist")
    twin = args_twin(args)
    df, meta = load_log_with_metadata(args.file)
    al = align_log(df, twin, allow_mirror=not args.no_mirror)
    info = al.to_dict()
    if out is not None:
        moved = apply_alignment(df, al.rotate_deg, al.translate, al.mirror)
        check_fit(moved, twin, f"{args.file} (aligned)")
        write_log(moved, out, metadata={**meta, "aligned": info, **_twin_meta(twin)})
        info["out"] = str(out)
    if args.json:
        print(json.dumps(_json_safe(info), default=str))
    else:
        _print_summary(f"ldt twin align: {args.file} onto {_twin_label(twin)}", info)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import shutil
    import tempfile

    from testbed.twin.calibrate import calibrate, write_demand

    out = Path(args.out)
    if out.suffix not in (".yaml", ".yml"):
        raise UserError(f"--out {args.out!r}: a demand file ends in .yaml")
    if not out.parent.is_dir():
        raise UserError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist")
    if args.record is not None and not 0 < args.record <= 600:
        raise UserError(f"--record {args.record:g}: allowed: > 0 and <= 600 minutes")
    twin = args_twin(args)  # a bad --twin is refused before the log is read
    with tempfile.TemporaryDirectory(prefix="ldt-calibrate-") as tmp:
        cal = calibrate(args.file, twin, Path(tmp), seed=args.seed, check=not args.no_check)
        routes = out.with_suffix(".rou.xml")
        shutil.copyfile(cal.sampled.routes_path, routes)
    write_demand(cal, out, args.file)
    recorded = []
    if args.record is not None:
        from testbed.twin.calibrate import recorded_densities
        from testbed.twin.schema import load_log

        recorded = recorded_densities(twin, out, load_log(args.file), args.record, seed=args.seed)
    summary = {**cal.summary(), "out": str(out), "routes": str(routes)}
    if args.json:
        print(json.dumps({"summary": summary, "demand": cal.demand, "flows": cal.flows,
                          "densities": cal.densities, "recorded": recorded}, default=str))
        return 0
    _print_summary(f"ldt twin calibrate: {args.file} onto {_twin_label(twin)}", summary)
    from rich.table import Table

    from testbed.progress import output_console

    flows = Table(title="vehicles/h per movement: the log's matched tracks, routeSampler's sample")
    for c in ("route", "log", "sampled"):
        flows.add_column(c, justify="left" if c == "route" else "right")
    for r in cal.flows:
        flows.add_row(r["route"], f"{r['log_per_h']:.1f}", f"{r['sampled_per_h']:.1f}")
    output_console().print(flows)
    if cal.densities:
        dens = Table(title="objects in the density area per frame: the log (perceived) and SUMO on the sampled "
                     "routes (every object)")
        for c in ("class", "log", "recorded", "recorded / log"):
            dens.add_column(c, justify="left" if c == "class" else "right")
        for r in cal.densities:
            dens.add_row(r["class"], f"{r['log']:.3f}", "-" if r["recorded"] is None else f"{r['recorded']:.3f}",
                         "-" if r["ratio"] is None else f"{r['ratio']:.2f}")
        output_console().print(dens)
    if recorded:
        rec = Table(title=f"objects in the density area per frame: the log and the twin recorded with these counts "
                    f"for {args.record:g} min (both RSU-perceived)")
        for c in ("class", "log", "recorded", "recorded / log"):
            rec.add_column(c, justify="left" if c == "class" else "right")
        for r in recorded:
            rec.add_row(r["class"], f"{r['log']:.3f}", f"{r['recorded']:.3f}",
                        "-" if r["ratio"] is None else f"{r['ratio']:.2f}")
        output_console().print(rec)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from testbed.twin.schema import load_log_with_metadata
    from testbed.twin.show import render_top_view

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    if not out.parent.is_dir():  # before the log is read: the folder is not made for you
        raise UserError(f"--out {str(out)!r}: folder {str(out.parent)!r} does not exist")
    asked = args_twin(args, required=False)  # a bad --twin is refused before the log is read
    df, meta = load_log_with_metadata(args.file)
    name = asked if asked is not None else _meta_twin(meta)
    net_path, rsu_xy, sensor_range = None, (0.0, 0.0), None
    if name:
        from testbed.twin.world import intersection_geometry

        net_path, rsu_xy, sensor_range = intersection_geometry(str(name))
    if args.seconds <= 0:
        raise UserError(f"--seconds {args.seconds}: allowed: > 0")
    render_top_view(df, out, net_path=net_path, rsu_xy=rsu_xy, sensor_range_m=sensor_range,
                    t_start=args.t_start, seconds=args.seconds)
    print(out)
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from testbed.twin.convert import parse_xy
    from testbed.twin.importer import import_map

    rsu = parse_xy(args.rsu, "--rsu")  # bad option values are refused before netconvert runs
    res = import_map(args.map, args.out, junction=args.junction, rsu_xy=rsu, rsu_height_m=args.rsu_height,
                     sensor_range_m=args.range, traffic_side=args.traffic_side, name=args.name, crop_m=args.crop,
                     counts=args.counts, force=args.force, calibration=args.calibration)
    d = res.discovered
    if args.json:
        print(json.dumps(_json_safe({"folder": str(res.folder), "net": str(res.net_path), **d}), default=str))
        return 0
    proposed = "asked for" if args.junction else "proposed: most incoming road lanes, nearest the map's centre"
    info = {
        "twin folder": f"{res.folder} (use: --twin {res.folder})",
        "junction": f"{res.junction.id} ({proposed})",
        "candidates": "; ".join(f"{c['id']}: {c['incoming_lanes']} lanes in, {c['arms']} arms, "
                                f"{c['distance_to_map_centre_m']:g} m from centre" for c in d["candidates"][:5]),
        "traffic side": f"{res.traffic_side} ({res.traffic_side_from})",
        "approaches": "; ".join(f"{a['edge']} {a['speed_limit_kmh']:g} km/h, {a['lanes']} lane(s)"
                                for a in d["approaches"]),
        "movements": ", ".join(m["key"] for m in d["movements"]),
        "signals": "; ".join(f"{s['id']} ({s['phases']} phases, {s['cycle_s']:g} s"
                             f"{', the junction' if s['controls_centre'] else ''})" for s in d["signals"]) or "none",
        "crosswalks": "; ".join(f"across {'/'.join(c['crosses'])} at {c['distance_m']:g} m"
                                for c in d["crosswalks"]) or "none",
        "notes": "; ".join(d.get("notes") or []) or "-",
    }
    _print_summary(f"ldt twin import: {args.map}", info)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from testbed.twin.bench import print_bench, run_bench

    twin = args_twin(args, required=False) or "intersection-1"
    report = run_bench(twin, quick=args.quick, progress=not args.json)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_bench(report)
    return 0
