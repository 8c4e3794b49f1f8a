"""``ldt link ...``: run, measure and inspect emulated links."""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time

from testbed.errors import UserError


def register(groups: argparse._SubParsersAction) -> None:
    link = groups.add_parser("link", help="emulated V2X links: run relays, benchmark fidelity, list profiles",
                             description="Emulated V2X links (user-space netem with relays, traces and pcap).")
    sub = link.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(link))
    sub.required = True

    run = sub.add_parser("run", help="relay UDP/TCP through a link profile until Ctrl-C or --duration",
                         description="Relay UDP datagrams and TCP streams through an emulated link. "
                         "'up' is client->target, 'down' target->client.")
    run.add_argument("--profile", help="profile name (profiles/links/NAME.yaml) or path; the netem-style "
                     "settings below change it, or make a link of their own without it")
    run.add_argument("--udp", action="append", default=[], metavar="LISTEN=TARGET",
                     help="UDP relay, host:port=host:port (repeatable)")
    run.add_argument("--tcp", action="append", default=[], metavar="LISTEN=TARGET",
                     help="TCP stream relay, host:port=host:port (repeatable)")
    run.add_argument("--seed", type=int, default=0, help="random seed of every impairment (default 0)")
    run.add_argument("--pcap", metavar="FILE", help="write delivered packets, at egress time, to a pcap file")
    run.add_argument("--log", metavar="FILE", help="one row per packet to FILE.parquet or FILE.csv")
    run.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    run.add_argument("--distance", type=float, metavar="M", help="initial CAV-RSU distance in metres")
    run.add_argument("--control", metavar="HOST:PORT",
                     help='UDP control port taking JSON: {"distance_m": 12}, {"outage": true}, '
                     '{"profile": "NAME"}, {"counters": true}, {"set": ["delay=30ms"]}, {"show": true}; '
                     '`ldt link ctl` speaks it')
    run.add_argument("--realtime", metavar="PRESET|FILE", default=None,
                     help="how the relay thread is timed: a preset (rt, off) or a YAML file of realtime "
                     "settings (docs/links.md, Relay timing; default: $LDT_REALTIME, else rt)")
    run.add_argument("--json", action="store_true", help="print the final counters as JSON")
    _add_setting_flags(run)
    run.set_defaults(handler=cmd_run)

    bench = sub.add_parser("bench", help="measure the emulator's fidelity and capacity against a direct path",
                           description="Fidelity and capacity benchmark of the relays on loopback: delay error, "
                           "delay distribution, order, loss, shaped rate, capacity and CPU cost, each next to "
                           "its configured value and a direct loopback path measured in the same run.")
    bench.add_argument("--profile", default="wifi-5ghz", help="profile whose delay, jitter and loss are measured")
    bench.add_argument("--json", action="store_true", help="print results as JSON instead of a table")
    bench.add_argument("--markdown", action="store_true",
                       help="also print the timing check as a Markdown table (variants side by side)")
    bench.add_argument("--quick", action="store_true", help="fewer packets and rates (a smoke run, not a verdict)")
    bench.add_argument("--only", action="append", default=[], metavar="CHECK",
                       help="run only these checks (repeatable): delay, distribution, loss, rate, capacity, timing")
    bench.add_argument("--variant", action="append", default=[], metavar="CONFIG[+log][+gil]",
                       help="relay timing config for the timing check (repeatable, measured back to back): a preset "
                       "(off, rt), a YAML file of realtime settings, or PRESET-MECHANISM to turn one off "
                       "(e.g. rt-fifo); +log adds the packet log, +gil a GIL-holding thread (default: rt, as runs)")
    bench.add_argument("--load", action="append", default=[], choices=("as-is", "busy"),
                       help="host loads of the timing check, and of --mode shell's delay and loss checks "
                       "(repeatable; busy: one CPU-bound worker per core; default both, for --mode shell as-is)")
    bench.add_argument("--seed", type=int, default=1)
    bench.add_argument("--mode", choices=("relay", "shell", "tcp-loss"), default="relay",
                       help="relay: the socket relays (default); shell: a link shell (root) beside the relay and "
                       "the direct path: delay error, loss, iperf3 rate (checks delay, loss, rate); tcp-loss: one "
                       "TCP flow under Bernoulli loss, kernel TCP in a link shell and the TCP relay, against the "
                       "Mathis bound (root; figure to ./tcp-loss-mathis.png)")
    bench.set_defaults(handler=cmd_bench)

    ctl = sub.add_parser("ctl", help="change a running relay (ldt link run --control) parameter by parameter",
                         description="Talk to the control port of a running `ldt link run --control HOST:PORT`: "
                         "`set delay=30ms loss=2% rate=10mbit` (netem's words, as `ldt link run --delay ...`; "
                         "up.KEY or down.KEY for one direction), `outage on|off`, `distance M|none`, `show`, "
                         "`counters`, `profile NAME`.")
    ctl.add_argument("address", metavar="HOST:PORT", help="the relay's control port")
    ctl.add_argument("action", choices=CTL_ACTIONS, help="what to do")
    ctl.add_argument("values", nargs="*", metavar="VALUE", help="KEY=VALUE for set; on|off, metres, a profile")
    ctl.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait S seconds for the reply (2)")
    ctl.add_argument("--json", action="store_true", help="print the relay's reply as JSON")
    ctl.set_defaults(handler=cmd_ctl)

    lst = sub.add_parser("list", help="list the link profiles found", description="List link profiles.")
    lst.set_defaults(handler=cmd_list)

    show = sub.add_parser("show", help="validate a profile and print what it configures",
                          description="Validate a link profile and print its parameters and sources.")
    show.add_argument("profile", help="profile name or path")
    show.set_defaults(handler=cmd_show)

    shell = sub.add_parser("shell", help="run a program in a network namespace behind the emulated link (root)",
                           description="Run CMD in a new network namespace whose only route crosses the emulated "
                           "link: IP packets, so the program's own kernel TCP meets the loss, queue and rate. "
                           "CMD reaches the namespace the shell started in at $LDT_SHELL_PEER (the outermost "
                           "shell's at $LDT_SHELL_BASE). Needs root. docs/links.md, Link shell.")
    shell.add_argument("--profile", required=True, help="profile name (profiles/links/NAME.yaml) or path")
    shell.add_argument("--down", metavar="PROFILE", help="take the down direction (to CMD) from this profile")
    shell.add_argument("--up", metavar="PROFILE", help="take the up direction (from CMD) from this profile")
    shell.add_argument("--seed", type=int, default=0, help="random seed of every impairment (default 0)")
    shell.add_argument("--log", metavar="FILE", help="one row per IP packet to FILE.parquet or FILE.csv")
    shell.add_argument("--pcap", metavar="FILE", help="the real IP packets, from the capture point --pcap-at")
    shell.add_argument("--pcap-at", choices=("egress", "ingress"), default="egress",
                       help="egress: what the link delivered, when it left the link (default, as the relays); "
                       "ingress: all that was sent, lost packets included, when it entered (the senders' view)")
    shell.add_argument("--control", metavar="HOST:PORT",
                       help="UDP control port, as for `ldt link run` (distance, outage, profile swap)")
    shell.add_argument("--realtime", metavar="PRESET|FILE", default=None,
                       help="how the forwarding thread is timed (as for `ldt link run`; default: "
                       "$LDT_REALTIME, else rt)")
    shell.add_argument("--offload", action=argparse.BooleanOptionalAction, default=True,
                       help="TSO super-packets through the TUN devices, the model still per MTU-sized segment "
                       "(default on; --no-offload: every packet at most the MTU)")
    shell.add_argument("--quiet", action="store_true", help="no ready line and no counters on stderr")
    shell.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD ...",
                       help="the program and its arguments (default: $SHELL)")
    shell.set_defaults(handler=cmd_shell)


CTL_ACTIONS = ("set", "outage", "distance", "show", "counters", "profile")


def _add_setting_flags(parser: argparse.ArgumentParser) -> None:
    """``--delay 20ms --jitter 2ms --loss 1% --rate 30mbit ...``: one flag per setting of testbed.net.profile."""
    from testbed.net.profile import SETTINGS

    group = parser.add_argument_group("netem-style settings (a profile inline; docs/links.md)")
    for key, text in SETTINGS.items():
        group.add_argument(f"--{key}", dest=_setting_dest(key), metavar="VALUE", help=text.replace("%", "%%"))


def _setting_dest(key: str) -> str:
    return "set_" + key.replace("-", "_")


def inline_settings(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """The settings flags given, as (``KEY=VALUE`` tokens, each as typed: ``--delay 20ms``)."""
    from testbed.net.profile import SETTINGS

    given = [(k, getattr(args, _setting_dest(k), None)) for k in SETTINGS]
    given = [(k, v) for k, v in given if v is not None]
    keys = {k for k, _ in given}
    if "rate" in keys and keys & {"trace", "uplink-trace", "downlink-trace"}:
        raise UserError("--rate and a trace: give one of a constant rate or a Mahimahi trace")
    return [f"{k}={v}" for k, v in given], [f"--{k} {v}" for k, v in given]


def link_profile_of(args: argparse.Namespace):
    """``--profile``, changed by the settings flags, or a link of the flags alone (``inline``)."""
    from testbed.net.profile import load_profile, with_settings

    tokens, shown = inline_settings(args)
    if args.profile is None and not tokens:
        raise UserError("ldt link run needs --profile NAME, or netem-style settings (--delay 20ms --loss 1% ...)")
    base = load_profile(args.profile) if args.profile is not None else None
    if not tokens:
        return base
    return with_settings(base, tokens, shown=shown, name=f"{base.name}+inline" if base is not None else "inline")


def _controlled_relay(profile, **kwargs):
    """A LinkRelay whose control port also takes ``{"set": ["delay=30ms", ...]}`` (the settings of
    testbed.net.profile, applied to the running link's profile through the profile loader) and
    ``{"show": true}`` (the profile in the file's form): what ``ldt link ctl`` sends."""
    from testbed.net.profile import profile_data, with_settings
    from testbed.net.runtime import LinkRelay

    class ControlledRelay(LinkRelay):
        def apply_command(self, command):
            if not isinstance(command, dict) or not ({"set", "show"} & set(command)):
                return super().apply_command(command)
            tokens = command.get("set", [])
            if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
                raise ValueError("set takes a list of KEY=VALUE strings")
            if tokens:
                assert self.link is not None
                self.link.set_profile(with_settings(self.link.profile, tokens, where="set"))
            reply = super().apply_command({k: v for k, v in command.items() if k not in ("set", "show")})
            if command.get("show"):
                reply["settings"] = profile_data(self.link.profile)
            return reply

    return ControlledRelay(profile, **kwargs)


def cmd_run(args: argparse.Namespace) -> int:
    from testbed.net.realtime import DEFAULT_PRESET, config_from_env, load_config
    from testbed.net.sockets import format_address, parse_address, parse_mapping

    profile = link_profile_of(args)
    realtime = (load_config(args.realtime) if args.realtime is not None
                else config_from_env(load_config(DEFAULT_PRESET)))
    udp = [parse_mapping(x, "--udp") for x in args.udp]
    tcp = [parse_mapping(x, "--tcp") for x in args.tcp]
    control = parse_address(args.control, "--control") if args.control else None
    if args.duration is not None and args.duration <= 0:
        raise UserError(f"--duration {args.duration}: allowed: > 0 seconds")
    if args.distance is not None and args.distance < 0:
        raise UserError(f"--distance {args.distance}: allowed: >= 0 metres")
    relay = _controlled_relay(profile, udp=udp, tcp=tcp, seed=args.seed, log_path=args.log, pcap_path=args.pcap,
                              control=control, realtime=realtime)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = time.monotonic()
    try:
        relay.start()
        # --duration counts from the moment the relay forwards: its start (mlockall of the process's
        # memory, under `rt`) can take seconds on a busy host, and packets sent on "ready" must get through
        started = time.monotonic()
        if args.distance is not None:
            relay.link.set_distance(args.distance)
        parts = [f"profile={profile.name}", f"seed={args.seed}"]
        parts += [f"udp={format_address(a)}->{format_address(t)}" for a, (_, t) in zip(relay.udp_addresses, udp)]
        parts += [f"tcp={format_address(a)}->{format_address(t)}" for a, (_, t) in zip(relay.tcp_addresses, tcp)]
        if relay.control_bound:
            parts.append(f"control={format_address(relay.control_bound)}")
        print("ldt link: ready " + " ".join(parts), flush=True)
        print(f"ldt link: relay timing: {relay.reactor.realtime_state.summary()}", flush=True)
        while not stop.is_set():
            remaining = None if args.duration is None else args.duration - (time.monotonic() - started)
            if remaining is not None and remaining <= 0:
                break
            stop.wait(0.2 if remaining is None else min(0.2, remaining))
            error = relay.reactor.error
            if isinstance(error, UserError):
                raise error  # e.g. the log's disk is full: one line, what was logged is kept
            if error is not None:
                raise RuntimeError("the relay's reactor failed") from error
    finally:
        relay.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    counters = relay.link.counters.as_dict() if relay.link else {}
    elapsed = time.monotonic() - started
    timing = relay.timing_rows() if relay.link else []  # the emulator's own error, from the closed log
    if args.json:
        print(json.dumps({"profile": profile.name, "elapsed_s": round(elapsed, 3), "counters": counters,
                          "timing": [{k: None if v != v else v for k, v in row.items()} for row in timing]}))
    else:
        print_counters(profile.name, counters, elapsed)
        print_timing(timing, logged=args.log is not None)
    return 0


def print_counters(name: str, counters: dict, elapsed_s: float) -> None:
    from rich.table import Table

    from testbed.net.link import FATE_NAMES
    from testbed.progress import output_console

    table = Table(title=f"link {name}: {elapsed_s:.1f} s")
    table.add_column("direction")
    for fate in FATE_NAMES:
        table.add_column(fate, justify="right")
    for direction in ("down", "up"):
        row = counters.get(direction, {})
        table.add_row(direction, *(f"{row[f]['packets']} pkt / {row[f]['bytes']} B" for f in FATE_NAMES))
    output_console().print(table)
    by_direction = counters.get("kernel_drops_by_direction", {})
    print("kernel socket drops (the relay did not read in time; not link loss): "
          + (", ".join(f"{d} {n}" for d, n in by_direction.items()) or str(counters.get("kernel_drops", 0))))


def print_timing(rows: list[dict], logged: bool) -> None:
    """The rows of ``link_timing`` (testbed.net.timing): how far the relay's sends were from the model's."""
    if not logged:
        print("emulator timing error: not measured (it is read from the packet log: give --log)")
        return
    if not rows:
        print("emulator timing error: no packet crossed the link")
        return
    print(f"emulator timing error (actual - scheduled egress; late: over {rows[0]['late_after_ms']} ms):")
    for r in rows:
        err = "/".join(f"{r[k]:.3f}" for k in ("err_p50_ms", "err_p99_ms", "err_max_ms"))
        print(f"  {r['direction']:4s} {r['transport']}: p50/p99/max {err} ms, late {r['late']}, "
              f"{r['packets']} in, {r['delivered']} delivered, {r['emulated_drops']} emulated drops, "
              f"{r['kernel_drops']} kernel drops, {r['send_errors']} send errors")


def cmd_bench(args: argparse.Namespace) -> int:
    if args.mode == "shell":
        from testbed.net.shell.bench import cmd_bench_shell

        return cmd_bench_shell(args)
    if args.mode == "tcp-loss":
        from testbed.net.shell.mathis import cmd_bench_tcp_loss

        return cmd_bench_tcp_loss(args)
    from testbed.net import bench

    checks = args.only or list(bench.CHECKS)
    unknown = [c for c in checks if c not in bench.CHECKS]
    if unknown:
        raise UserError(f"--only {unknown[0]!r}: unknown check; allowed: {', '.join(bench.CHECKS)}")
    variants = tuple(bench.parse_variant(v) for v in args.variant) or (bench.Variant(),)
    loads = tuple(args.load) or ("as-is", "busy")
    report = bench.run_bench(args.profile, checks=checks, quick=args.quick, seed=args.seed, progress=not args.json,
                             variants=variants, loads=loads)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        bench.print_report(report)
    if args.markdown:
        print(bench.timing_markdown(report))
    return 0


def cmd_shell(args: argparse.Namespace) -> int:
    from testbed.net.shell.command import cmd_shell as run_shell

    return run_shell(args)


def ctl_command(action: str, values: list[str]) -> dict:
    """The control port's JSON for ``ldt link ctl ADDR ACTION VALUE...``; a bad value is a UserError naming it."""
    from pathlib import Path

    from testbed.net.profile import parse_setting

    def one(what: str) -> str:
        if len(values) != 1:
            raise UserError(f"ldt link ctl {action}: takes one value ({what}), got {len(values)}")
        return values[0]

    if action == "set":
        if not values:
            raise UserError("ldt link ctl set: give KEY=VALUE settings (e.g. delay=30ms loss=2%)")
        tokens = []
        for token in values:  # checked here, so a typo is refused before anything is sent
            scope, key, value = parse_setting(token, where="set")
            if key.endswith("trace"):  # the relay may run elsewhere: send the file's absolute path
                token = f"{'' if scope == 'both' else scope + '.'}{key}={Path(value)}"
            tokens.append(token)
        return {"set": tokens}
    if action == "outage":
        state = one("on or off").lower()
        if state not in ("on", "off"):
            raise UserError(f"ldt link ctl outage {values[0]}: allowed: on, off")
        return {"outage": state == "on"}
    if action == "distance":
        text = one("metres, or none").lower()
        if text == "none":
            return {"distance_m": None}
        try:
            metres = float(text.removesuffix("m"))
        except ValueError:
            raise UserError(f"ldt link ctl distance {values[0]}: not a number of metres (or none)") from None
        if not metres >= 0:
            raise UserError(f"ldt link ctl distance {values[0]}: allowed: >= 0 metres")
        return {"distance_m": metres}
    if action == "profile":
        return {"profile": one("a profile name or path")}
    if values:
        raise UserError(f"ldt link ctl {action}: takes no value, got {' '.join(values)}")
    return {"show": True, "counters": True} if action == "show" else {"counters": True}


def cmd_ctl(args: argparse.Namespace) -> int:
    import socket

    from testbed.net.sockets import format_address, parse_address

    command = ctl_command(args.action, list(args.values))
    address = parse_address(args.address, "HOST:PORT")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(args.timeout)
        sock.sendto(json.dumps(command).encode(), address)
        try:
            data, _ = sock.recvfrom(1 << 20)
        except (TimeoutError, ConnectionRefusedError):
            raise UserError(f"no reply from {format_address(address)} within {args.timeout:g} s: is "
                            f"`ldt link run --control {format_address(address)}` running?") from None
    reply = json.loads(data)
    if not reply.get("ok"):
        raise UserError(f"the relay at {format_address(address)} refused it: {reply.get('error')}")
    if args.json:
        print(json.dumps(reply))
        return 0
    print(f"link {reply.get('profile')}: {'up' if reply.get('up') else 'down'}")
    if "settings" in reply:
        import yaml

        print(yaml.safe_dump({k: v for k, v in reply["settings"].items() if k in ("range_m", "down", "up")},
                             sort_keys=False).rstrip())
    if "counters" in reply:
        c = reply["counters"]
        for d in ("down", "up"):
            row = c.get(d, {})
            print(f"{d}: " + ", ".join(f"{fate} {v['packets']}" for fate, v in row.items()))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from testbed.net.profile import list_profiles, load_profile

    for path in list_profiles():
        profile = load_profile(path)
        print(f"{profile.name:16s} {path}  {profile.description.splitlines()[0] if profile.description else ''}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    import dataclasses

    from testbed.net.profile import load_profile

    profile = load_profile(args.profile)
    print(f"name: {profile.name}  (from {profile.source_file})")
    if profile.range_m is not None:
        print(f"range_m: {profile.range_m}")
    for o in profile.outages:
        print(f"outage: start {o.start_s} s for {o.duration_s} s" + (f", every {o.every_s} s" if o.every_s else ""))
    for name in ("down", "up"):
        spec = profile.direction(name)
        print(f"{name}:")
        for field in dataclasses.fields(spec):
            value = getattr(spec, field.name)
            if field.name == "rate" and value is not None and value.trace is not None:
                value = (f"trace {value.trace.path} ({len(value.trace.opportunities_ms)} opportunities, "
                         f"period {value.trace.period_ms} ms, mean {value.trace.mean_mbps(spec.mtu):.1f} Mbps), "
                         f"queue_bytes {value.queue_bytes}")
            print(f"  {field.name}: {value}")
        print(f"  mean loss: {spec.loss.mean_loss():.4f}")
    for key, text in profile.sources.items():
        print(f"source {key}: {text}")
    return 0
