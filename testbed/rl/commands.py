"""``ldt agents ...``: datasets from object logs, TD3+BC training and sweeps, evaluation, bundles, signing, bench."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from testbed.errors import UserError
from testbed.twin.folder import add_twin_option, args_twin


def _add_network_args(parser: argparse.ArgumentParser) -> None:
    """--hidden, --critic-hidden and --engine, the same for train and sweep."""
    parser.add_argument("--hidden", default="256,256", metavar="SIZES",
                        help="hidden layer widths of the actor (and of each critic unless --critic-hidden), "
                        "comma-separated (default 256,256)")
    parser.add_argument("--critic-hidden", metavar="SIZES",
                        help="hidden layer widths of each twin critic (default: --hidden); the critics are not "
                        "shipped, so narrow ones let a wide actor train faster (reference engine only)")
    parser.add_argument("--engine", choices=("reference", "fast"), default="reference",
                        help="reference: the readable autograd TD3+BC (default); fast: the hand-written engine, "
                        "same steps to float32 rounding, fewer seconds per step (recorded in run.json and the "
                        "bundle)")


def _add_eval_seed_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eval-seed", type=int, default=0, metavar="SEED",
                        help="world (traffic) seed of the closed-loop evaluation and of the seed selection, 0-999 "
                        "(default 0; seeds from 1000 on are the HiL matrix's); recorded in run.json, every curve row "
                        "and the bundle manifest")
    # the literals are testbed.rl.sweep.EVAL_TRAFFIC(_MODES): every `ldt` process builds this parser, and
    # testbed.rl.sweep pulls in scipy and pandas (tests/rl/test_eval_traffic.py holds them equal)
    parser.add_argument("--eval-traffic", default="replay", choices=("replay", "reactive"),
                        help="traffic of the closed-loop evaluation: replay (default, the paper's HiL: the cached "
                        "recording of the --eval-seed world replayed around the ego) or reactive (SUMO's drivers); "
                        "recorded with the seeds in run.json and the bundle manifest")


def _add_route_arg(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--route", metavar="APPROACH-MOVEMENT",
                        help=f"{what}: the approach edge and the movement, e.g. S2C-right or W2C-left (a bad name is "
                        "refused with the twin's routes); default: the movement's route from the twin's default "
                        "approach")


def _add_eval_twin_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--intersection", help="the twin the evaluation drives (default: the dataset's; it must be "
                        "the dataset's twin)")
    add_twin_option(parser)


def eval_target(dataset: str, args: argparse.Namespace) -> tuple[str | None, str | None]:
    """(twin, route key) a train / sweep evaluates on, checked before any folder is made: the twin of
    --intersection / --twin (None: the dataset's), which must be the one the dataset was built at, and
    --route (None: the default), which must be a route of that twin and of the dataset's movement."""
    twin = args_twin(args, required=False)
    if twin is None and args.route is None and not Path(dataset).is_file():
        return None, None  # nothing to read the route or twin from; the missing dataset is refused where it is read
    from testbed.rl.dataset import load_dataset
    from testbed.rl.lanes import LaneMap
    from testbed.twin.folder import twin_ref

    meta = load_dataset(dataset).meta
    if twin is None and meta.get("twin"):  # an imported twin's dataset names its folder: no --twin needed
        try:
            twin = twin_ref(None, meta["twin"])
        except UserError as e:
            raise UserError(f"{dataset} was built at the twin folder {meta['twin']}: {e}; give --twin DIR") from None
    route_key = args.route if args.route is not None else meta.get("route")  # a one-route dataset: its route
    if twin is None and route_key is None:
        return None, None
    lanes = LaneMap.for_intersection(twin if twin is not None else meta.get("intersection"))
    if twin is not None and lanes.name != meta.get("intersection"):
        raise UserError(f"{dataset} was built at {meta.get('intersection')}, the twin given is {lanes.name}: give "
                        "that dataset's twin")
    if route_key is None:
        return twin, None
    route = lanes.route_named(route_key)
    if route.direction != meta.get("direction"):
        same = [k for k in lanes.route_keys if k.endswith(f"-{meta.get('direction')}")]
        raise UserError(f"--route {route_key} is a {route.direction} route; {dataset} holds {meta.get('direction')} "
                        f"transitions: allowed: {', '.join(same)}")
    if meta.get("approach") is not None and route.approach != meta["approach"]:
        raise UserError(f"--route {route_key}: {dataset} holds only route {meta.get('route')}'s transitions; evaluate "
                        f"on that route (leave --route out) or build a dataset of {route_key}")
    return twin, route.key


def register(groups: argparse._SubParsersAction) -> None:
    agents = groups.add_parser("agents", help="local driving agents: datasets, TD3+BC training, evaluation, bundles",
                               description="Local driving agents learned offline (TD3+BC) from the human driving "
                               "an RSU recorded, evaluated in closed loop in the SUMO twin.")
    sub = agents.add_subparsers(dest="command", metavar="SUBCOMMAND", parser_class=type(agents))
    sub.required = True
    agents.set_defaults(extra="agents")  # torch and the twin (testbed/extras.py)

    ds = sub.add_parser("dataset", help="build POMDP transitions (o, a, r, o') from object logs",
                        description="Build the transitions of one intersection and movement from recorded "
                        "object logs (ldt twin record, or a real RSU's log in the same schema).")
    ds.add_argument("logs", nargs="+", metavar="LOG", help="object logs (.parquet or .csv)")
    ds.add_argument("--intersection", help="intersection number or twin profile")
    add_twin_option(ds)
    ds.add_argument("--direction", choices=("right", "left", "straight"),
                    help="the movement, every approach's tracks (give this or --route)")
    ds.add_argument("--route", metavar="APPROACH-MOVEMENT",
                    help="one route, e.g. S2C-right: only the tracks that fit it are egos, every other track stays "
                    "as surrounding traffic; recorded in the dataset, and from it in the bundle an agent trained on "
                    "it makes")
    ds.add_argument("--out", required=True, help="dataset file (.npz)")
    ds.add_argument("--condition", action="append", default=[], metavar="COLUMN=VALUE",
                    help="keep only transitions with this condition tag (repeatable), e.g. weather=rain")
    ds.add_argument("--reward", default="default", help="reward profile (profiles/rl/NAME.yaml or a path)")
    ds.add_argument("--json", action="store_true")
    ds.set_defaults(handler=cmd_dataset)

    tr = sub.add_parser("train", help="train a local agent with TD3+BC (several seeds, best one bundled)",
                        description="Train TD3+BC on a dataset, one run per seed (resumable), evaluating each "
                        "in closed loop in the twin; the seed with the fewest collisions on those evaluation "
                        "episodes (then the best normalized reward) becomes the bundle at --out.")
    tr.add_argument("dataset")
    tr.add_argument("--lambda", dest="lambda_", type=float, default=0.05,
                    help="the paper's lambda: lambda * Q - (pi - a)^2 in the raw form, alpha of lambda / mean|Q| in "
                    "the normalized form")
    tr.add_argument("--form", choices=("raw", "normalized"), default="raw",
                    help="raw: the paper's eq. 9 as printed (default); normalized: Fujimoto and Gu's lambda / mean|Q|")
    tr.add_argument("--seeds", default="10", help="number of seeds, or a comma-separated list (default 10, the "
                    "paper's)")
    tr.add_argument("--steps", type=int, default=20000)
    tr.add_argument("--eval-every", type=int, default=400)
    tr.add_argument("--episodes", type=int, default=5, help="closed-loop episodes per evaluation (default 5)")
    tr.add_argument("--density", default="mixed", choices=("low", "middle", "high", "mixed"))
    tr.add_argument("--jobs", type=int, default=2, help="seeds trained side by side (default 2)")
    _add_eval_seed_arg(tr)
    _add_route_arg(tr, "the route the closed-loop evaluation drives and the seed is selected on (recorded in the "
                   "bundle: a CAV on another approach of this twin refuses it)")
    _add_eval_twin_args(tr)
    tr.add_argument("--out", required=True, help="bundle folder, e.g. agents/intersection-1-right")
    tr.add_argument("--runs", help="where the per-seed runs go (default runs/agents/<bundle name>)")
    _add_network_args(tr)
    tr.set_defaults(handler=cmd_train)

    sw = sub.add_parser("sweep", help="the paper's lambda sweep over seeds: learning curves, PNG + CSV (Fig. 7)",
                        description="Train every (lambda, seed) with closed-loop evaluation, resumable, and "
                        "plot the mean normalized reward per lambda with its 95 %% interval.")
    sw.add_argument("dataset")
    # no default here: the grid lives in testbed.rl.sweep, which pulls in scipy and pandas, and
    # every `ldt` process (each node of a run too) builds this parser
    sw.add_argument("--lambdas", default=None,
                    help="the lambda grid (default: testbed.rl.sweep.DEFAULT_LAMBDAS, 0.02-2.5 around the "
                    "paper's 0.05 and 0.5, and TD3+BC's 2.5)")
    sw.add_argument("--seeds", default="10", help="number of seeds, or a comma-separated list (default 10)")
    sw.add_argument("--steps", type=int, default=20000)
    sw.add_argument("--eval-every", type=int, default=400)
    sw.add_argument("--episodes", type=int, default=5)
    sw.add_argument("--density", default="mixed", choices=("low", "middle", "high", "mixed"))
    sw.add_argument("--form", default="raw,normalized",
                    help="raw (the paper's eq. 9 as printed), normalized (lambda / mean|Q|), or both comma-separated "
                    "(default: both, into OUT/raw and OUT/normalized, with the lambda selection and Fig. 7 of both)")
    sw.add_argument("--jobs", type=int, default=2, help="runs side by side here (default 2; not with ray)")
    sw.add_argument("--executor", default="local", choices=("local", "ray"),
                    help="where the runs train: here, --jobs side by side (default), or as Ray tasks of one CPU "
                    "(a local Ray instance, or the cluster at --address; needs the cluster extra)")
    sw.add_argument("--address", default=None, help="ray: the Ray cluster (e.g. ray://head:10001, auto)")
    _add_eval_seed_arg(sw)
    _add_network_args(sw)
    _add_route_arg(sw, "the route every run's closed-loop evaluation drives")
    _add_eval_twin_args(sw)
    sw.add_argument("--out", required=True, help="sweep folder (runs, sweep_curves.csv, sweep_summary.csv, sweep.png)")
    sw.add_argument("--json", action="store_true")
    sw.set_defaults(handler=cmd_sweep)

    sel = sub.add_parser("select-lambda", help="lambda per intersection from finished sweeps, beside the paper's; "
                         "Fig. 7 with both forms", description="Read finished sweeps (one folder per intersection, "
                         "each holding one form or raw/ and normalized/), select the lambda of the highest converged "
                         "normalized reward per intersection and form, and write lambda_selection.csv / .md (beside "
                         "the paper's 0.05 at #1 and 0.5 at #2) and fig7.png (one row per intersection, raw and "
                         "normalized side by side).")
    sel.add_argument("sweeps", nargs="+", metavar="SWEEP", help="sweep folders (ldt agents sweep --out)")
    sel.add_argument("--out", required=True, help="folder for lambda_selection.csv, lambda_selection.md, fig7.png")
    sel.add_argument("--json", action="store_true")
    sel.set_defaults(handler=cmd_select_lambda)

    ev = sub.add_parser("eval", help="drive an agent (or the conventional planner) through the twin in closed loop",
                        description="Closed-loop episodes in the SUMO twin: normalized reward, safety, travel time, "
                        "collisions, for a bundle or for the conventional planner.")
    ev.add_argument("agent", help="bundle folder, or 'conventional'")
    ev.add_argument("--intersection", help="intersection number or twin profile")
    add_twin_option(ev)
    _add_route_arg(ev, "the route to drive")
    ev.add_argument("--direction", default=None, choices=("right", "left", "straight"),
                    help="the movement, from the intersection's default approach (default right; --route names "
                    "the approach too)")
    ev.add_argument("--episodes", type=int, default=10)
    ev.add_argument("--density", default="mixed", choices=("low", "middle", "high", "mixed"))
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--traffic", default="reactive", choices=("reactive", "replay"),
                    help="reactive (default: SUMO's drivers) or replay (the cached recording of world --seed "
                    "replayed around the ego, the paper's HiL)")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(handler=cmd_eval)

    show = sub.add_parser("show", help="verify a bundle (every file's sha256) and print its manifest",
                          description="Verify an agent bundle and print what it is.")
    show.add_argument("bundle")
    show.add_argument("--trust", metavar="PUB", help="also verify manifest.sig against this public key (operator.pub)")
    show.add_argument("--json", action="store_true")
    show.set_defaults(handler=cmd_show)

    kg = sub.add_parser("keygen", help="make the operator's Ed25519 signing key pair (operator.key, operator.pub)",
                        description="Write a new Ed25519 key pair into --out: operator.key (private, mode 0600; "
                        "keep it off RSUs and CAVs) and operator.pub (the key CAVs trust). Existing files are "
                        "kept unless --force.")
    kg.add_argument("--out", required=True, metavar="DIR", help="folder for operator.key and operator.pub (created)")
    kg.add_argument("--force", action="store_true", help="replace an existing key pair")
    kg.add_argument("--raw", action="store_true", help="write the raw 32-byte keys instead of PEM")
    kg.add_argument("--json", action="store_true")
    kg.set_defaults(handler=cmd_keygen)

    sg = sub.add_parser("sign", help="sign bundles with the operator key (writes manifest.sig beside manifest.json)",
                        description="Verify each bundle, then write manifest.sig: an Ed25519 signature over the "
                        "exact manifest.json bytes, naming the key id. An existing signature is replaced.")
    sg.add_argument("bundles", nargs="+", metavar="BUNDLE", help="bundle folders, e.g. agents/intersection-1-right")
    sg.add_argument("--key", required=True, metavar="FILE", help="the operator's private key (operator.key)")
    sg.add_argument("--json", action="store_true")
    sg.set_defaults(handler=cmd_sign)

    bench = sub.add_parser("bench", help="TD3+BC training throughput against d3rlpy, inference latency",
                           description="Gradient steps per second (batch 256, 256x256, obs 36, act 3) of this "
                           "TD3+BC and d3rlpy's TD3PlusBC side by side in one run, and the CAV's inference time.")
    bench.add_argument("--steps", type=int, default=2000, help="timed steps per repeat (default 2000)")
    bench.add_argument("--repeat", type=int, default=3)
    bench.add_argument("--dataset", help="a dataset file (default: synthetic data of the same shapes)")
    bench.add_argument("--no-d3rlpy", action="store_true", help="leave d3rlpy out")
    bench.add_argument("--agent",
                       help="bundle for the CAV inference timing (default: an untrained network of the same shape)")
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=cmd_bench)


def _conditions(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise UserError(f"--condition {item!r}: expected COLUMN=VALUE")
        out[key] = value
    return out


def hidden_sizes_of(text: str, option: str = "--hidden") -> tuple[int, ...]:
    """``"1024,1024,1024"`` -> (1024, 1024, 1024): the --hidden option, refused unless every width is >= 1."""
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"{option} {text!r}: expected comma-separated layer widths, e.g. 256,256") from None
    if not sizes or min(sizes) < 1:
        raise UserError(f"{option} {text!r}: every layer width must be >= 1")
    return sizes


def network_widths_of(args: argparse.Namespace) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """(actor widths, critic widths or None for "as the actor") of --hidden / --critic-hidden, checked
    with the engine before any folder is made: the fast engine has one width list for all networks."""
    hidden = hidden_sizes_of(args.hidden)
    critic = None if args.critic_hidden is None else hidden_sizes_of(args.critic_hidden, "--critic-hidden")
    if critic is not None and critic != hidden and args.engine == "fast":
        raise UserError(f"--critic-hidden {args.critic_hidden}: the fast engine trains critics as wide as the actor "
                        f"(--hidden {args.hidden}); use --engine reference")
    return hidden, critic


def _spec_widths(critic: tuple[int, ...] | None) -> dict[str, tuple[int, ...]]:
    """SweepSpec's critic field for --critic-hidden (none when not given, so the spec is as before)."""
    return {} if critic is None else {"critic_hidden_sizes": critic}


def _out_file(path: str) -> Path:
    p = Path(path)
    if not p.parent.exists():
        raise UserError(f"output {path!r}: folder {str(p.parent)!r} does not exist")
    return p


def cmd_dataset(args: argparse.Namespace) -> int:
    from testbed.progress import JobProgress
    from testbed.rl.dataset import build_dataset, dataset_steps
    from testbed.rl.reward import load_reward_config

    out = _out_file(args.out)
    twin, reward, conditions = args_twin(args), load_reward_config(args.reward), _conditions(args.condition) or None
    direction, approach = args.direction, None
    if args.route is not None:  # a bad or disagreeing --route: refused before any log is read
        from testbed.rl.lanes import resolve_route

        route = resolve_route(twin, args.route, args.direction)
        direction, approach = route.direction, route.approach
    elif direction is None:
        raise UserError("give --direction MOVEMENT (every approach's tracks) or --route APPROACH-MOVEMENT (one route)")
    # no line before the first log is read: a log that is missing or malformed stays a one-line error
    with JobProgress("agents dataset", total=dataset_steps(len(args.logs)), count=False, enabled=not args.json,
                     step=f"reading log 1 of {len(args.logs)}", first_line=False) as bar:
        ds = build_dataset(args.logs, twin, direction, reward_cfg=reward, conditions=conditions,
                           approach=approach, advance=bar.advance)
    ds.save(out)
    summary = ds.summary()
    if args.json:
        print(json.dumps({"out": str(out), "sha256": ds.sha256(), **summary}, default=str, indent=2))
    else:
        _print_mapping(f"dataset {out} ({summary.get('route') if approach else direction}, "
                       f"{summary.get('intersection')})",
                       {"sha256": ds.sha256(), **summary})
    return 0


def _print_mapping(title: str, info: dict) -> None:
    from rich.table import Table

    from testbed.progress import output_console

    table = Table(title=title, show_header=False)
    table.add_column("what")
    table.add_column("value")
    for k, v in info.items():
        if isinstance(v, dict):
            v = ", ".join(f"{a}: {_short(b)}" for a, b in v.items())
        table.add_row(str(k), _short(v))
    output_console().print(table)


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{a}: {_short(b)}" for a, b in v.items()) + "}"
    return str(v)


def cmd_train(args: argparse.Namespace) -> int:
    from testbed.rl.bundle import load_bundle
    from testbed.rl.sweep import (
        CONVERGED_POINTS,
        SweepSpec,
        choose_seed,
        collect_curves,
        plan_sweep,
        run_sweep,
        seeds_of,
    )

    hidden, critic = network_widths_of(args)
    widths = _spec_widths(critic)
    out = Path(args.out)
    if out.parent == Path("agents"):
        out.parent.mkdir(exist_ok=True)  # ./agents, the bundles' folder, is made as ./runs is, from any folder
    if not out.parent.exists():
        raise UserError(f"--out {args.out!r}: folder {str(out.parent)!r} does not exist")
    runs = Path(args.runs) if args.runs else Path("runs") / "agents" / out.name
    twin, route = eval_target(args.dataset, args)  # a bad --route / --twin: refused before any folder is made
    spec = SweepSpec(dataset=args.dataset, out_dir=str(runs), lambdas=(args.lambda_,), seeds=seeds_of(args.seeds),
                     steps=args.steps, eval_every=args.eval_every, episodes=args.episodes, density=args.density,
                     form=args.form, jobs=args.jobs, hidden_sizes=hidden, engine=args.engine,
                     eval_world_seed=args.eval_seed, eval_traffic=args.eval_traffic, route=route, twin=twin,
                     **widths)
    plan_sweep(spec)  # and so are bad --episodes, seeds, --eval-seed
    runs.mkdir(parents=True, exist_ok=True)
    summary = run_sweep(spec, progress=True)
    curves = collect_curves(spec)
    best_seed, per_seed = choose_seed(curves, args.lambda_)  # fewest collisions, then reward
    last = per_seed["normalized_reward"]
    src = runs / f"lambda-{args.lambda_:g}" / f"seed_{best_seed}" / "bundle"
    agent = load_bundle(src)  # verified before it is served
    tmp = out.parent / f".{out.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    if out.exists():
        if not (out / "manifest.json").is_file():
            shutil.rmtree(tmp)
            raise UserError(f"--out {args.out!r} exists and is not an agent bundle; not replacing it")
        shutil.rmtree(out)
    tmp.rename(out)
    load_bundle(out)
    selection = {"bundle": str(out), "best_seed": best_seed, "lambda": args.lambda_, "form": args.form,
                 "hidden_sizes": list(hidden), "critic_hidden_sizes": list(critic or hidden), "engine": args.engine,
                 "chosen_by": "fewest converged collisions per episode, then converged normalized reward "
                 "(the sweep's evaluation episodes)", "evaluation_seeds": spec.evaluation_seeds(),
                 "final_normalized_reward_per_seed": {int(k): float(v) for k, v in last.items()},
                 "final_collisions_per_seed": {int(k): float(v) for k, v in per_seed["collisions"].items()},
                 "runs": str(runs)}
    (runs / "selection.json").write_text(json.dumps(selection, indent=2) + "\n")
    final = summary.sort_values("step").iloc[-1]
    mine = curves[(curves["lambda_sweep"] == args.lambda_) & (curves["seed"] == best_seed)]
    steps = sorted(int(x) for x in mine.sort_values("step").tail(CONVERGED_POINTS)["step"])
    window = (f"the mean of its last {len(steps)} evaluation points, steps {steps[0]}-{steps[-1]}"
              + (", step 0 (untrained) among them: train longer for a converged figure" if 0 in steps else ""))
    print(f"agent bundle {out}: lambda {args.lambda_:g} ({args.form} form, {args.engine} engine), route "
          f"{agent.manifest.get('route')}, seed {best_seed} of {len(spec.seeds)} (fewest collisions, then reward): "
          f"collisions/episode {per_seed['collisions'][best_seed]:.3f} and normalized reward {last[best_seed]:.4f}, "
          f"{window}; every seed's mean normalized reward at step {int(final['step'])}: {final['mean']:.4f}; "
          f"{sum(agent.manifest['files'][f]['bytes'] for f in agent.manifest['files'])} bytes")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from testbed.rl.sweep import (
        DEFAULT_LAMBDAS,
        SweepSpec,
        _read_sweep,
        form_specs,
        parse_floats,
        plan_sweep,
        run_form_sweeps,
        seeds_of,
        select_lambda,
        selection_markdown,
    )

    hidden, critic = network_widths_of(args)  # a bad --hidden is refused before any folder is made
    widths = _spec_widths(critic)
    out = Path(args.out)
    forms = [f.strip() for f in args.form.split(",") if f.strip()]
    spec = SweepSpec(dataset=args.dataset, out_dir=str(out), lambdas=(DEFAULT_LAMBDAS if args.lambdas is None
                                                               else parse_floats(args.lambdas, "--lambdas")),
                     seeds=seeds_of(args.seeds), steps=args.steps, eval_every=args.eval_every, episodes=args.episodes,
                     density=args.density, form=forms[0] if forms else "raw", jobs=args.jobs, hidden_sizes=hidden,
                     engine=args.engine, eval_world_seed=args.eval_seed, eval_traffic=args.eval_traffic,
                     **dict(zip(("twin", "route"), eval_target(args.dataset, args))), **widths)
    specs = form_specs(spec, forms)  # a bad --form is refused before any folder is made
    plan_sweep(spec)  # and so are bad lambdas, seeds, --eval-seed
    out.mkdir(parents=True, exist_ok=True)
    rows = run_form_sweeps(spec, forms, progress=not args.json, executor=args.executor, address=args.address)
    if args.json:
        tables = {}
        for sp in specs:
            tables[sp.form] = select_lambda(_read_sweep(sp.out_dir)[1])[1].reset_index().to_dict(orient="records")
        print(json.dumps({"out": str(out), "forms": [sp.form for sp in specs], "engine": args.engine,
                          "selection": rows, "per_lambda": tables}, indent=2, default=str))
        return 0
    print(selection_markdown(rows), end="")
    print(f"wrote {out / 'lambda_selection.csv'}, {out / 'lambda_selection.md'}, {out / 'fig7.png'}; per form "
          f"sweep.png, sweep_summary.csv, sweep_curves.csv in {', '.join(sp.out_dir for sp in specs)}")
    return 0


def cmd_select_lambda(args: argparse.Namespace) -> int:
    from testbed.rl.sweep import selection_markdown, selection_rows, sweep_folders, write_selection

    folders = [f for s in args.sweeps for f in sweep_folders(s)]
    rows = selection_rows(folders)
    paths = write_selection(rows, Path(args.out), folders)
    if args.json:
        print(json.dumps({"selection": rows, "files": {k: str(v) for k, v in paths.items()}}, indent=2, default=str))
    else:
        print(selection_markdown(rows), end="")
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def agent_path(text: str) -> Path:
    """A bundle the user names, from any folder: the folder as given, else under ``$LDT_HOME`` or among the
    shipped agents (``agents/intersection-1-right``; a bare ``intersection-1-right`` means ``agents/...``);
    not found, one line naming every place looked in (testbed.config.find_data)."""
    from testbed.config import DataNotFound, find_data

    try:
        return find_data(text, "agent bundle", folder=True)
    except DataNotFound:
        bare = Path(text)
        if bare.is_absolute() or bare.parent != Path("."):
            raise
        return find_data(Path("agents") / bare, "agent bundle", folder=True)


def cmd_eval(args: argparse.Namespace) -> int:
    from testbed.rl.env import evaluate_policy

    if args.episodes < 1:
        raise UserError(f"--episodes {args.episodes}: allowed: >= 1")
    args.intersection = args_twin(args)  # --intersection N or --twin DIR: one reference from here on
    from testbed.rl.env import EnvConfig, LocalDrivingEnv, close_cached_envs
    from testbed.rl.lanes import LaneMap, resolve_route

    route = resolve_route(args.intersection, args.route, args.direction)  # a bad --route: refused before any work

    agent = None
    if args.agent != "conventional":
        from testbed.bundles.manifest import MANIFEST, BundleError, require_traffic_side, route_problem
        from testbed.rl.bundle import load_bundle
        from testbed.rl.dataset import twin_traffic_side

        agent = load_bundle(agent_path(args.agent))
        # an agent of the other side of the road would drive this twin mirrored: refused before any world
        require_traffic_side(args.agent, agent.manifest, twin_traffic_side(args.intersection))
        # and one of another movement (or, at its own twin, another approach) would drive a path it never learned
        problem = route_problem(agent.manifest, route.direction, route.approach,
                                LaneMap.for_intersection(args.intersection).name)
        if problem is not None:
            raise BundleError(args.agent, MANIFEST, f"{problem}; give --route {agent.manifest.get('route')} or "
                              "another agent" if agent.manifest.get("route") else problem)
    close_cached_envs()  # libsumo holds one world per process
    if agent is None:
        from testbed.rl.baseline import ConventionalPlanner

        policy = ConventionalPlanner(route)
        label = "conventional planner"
    else:
        policy = agent.act
        label = f"agent {args.agent} (lambda {agent.manifest.get('lambda')}, {agent.manifest.get('lambda_form')} form)"
        trained = ((agent.manifest.get("evaluation") or {}).get("local_range") or {}).get("reference")
        if trained != EnvConfig().range_reference:  # named, not refused: it still drives (issue 18)
            where = {"centre": "the junction centre", "rsu": "the RSU"}
            print(f"note: {args.agent} was trained in the local range around "
                  f"{where.get(trained, trained) if trained else 'the RSU (not recorded: made before 2026-12-21)'}; "
                  f"this evaluation's range is around {where[EnvConfig().range_reference]}", file=sys.stderr)
    from testbed.progress import JobProgress
    from testbed.rl.driver import EpisodeProgress

    with LocalDrivingEnv(args.intersection, route=route, density=args.density, seed=args.seed,
                         traffic=args.traffic) as env, \
            JobProgress("agents eval", total=args.episodes, unit="episodes", enabled=not args.json,
                        step="episode 1") as bar:
        res = evaluate_policy(policy, args.intersection, direction=route.direction, episodes=args.episodes,
                              env=EpisodeProgress(env, bar))
    flat = {k: v for k, v in res.items() if not isinstance(v, (list, dict))}
    if args.json:
        print(json.dumps({"agent": args.agent, **res}, default=str, indent=2))
    else:
        _print_mapping(f"{label} at {args.intersection}, route {route.key}, {args.density} density", flat)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from testbed.rl.bundle import load_bundle

    bundle = agent_path(args.bundle)
    agent = load_bundle(bundle)
    m = agent.manifest
    signature = _signature_of(bundle, args.trust)
    if args.json:
        print(json.dumps({"verified": True, "tree_sha256": agent.tree_sha256, "signature": signature, "manifest": m},
                         indent=2))
        return 0
    info = {k: m[k] for k in ("intersection", "direction", "approach", "route", "conditions", "lambda", "lambda_form",
                              "seed",
                              "training_steps",
                              "dataset_sha256") if k in m}
    # bundles made before the config named its engine were trained by the fast one
    info["engine"] = m.get("td3bc_config", {}).get("engine", "fast (not named: made before the field)")
    info["files"] = {name: f"{f['bytes']} B" for name, f in m.get("files", {}).items()}
    info["evaluation"] = m.get("evaluation", {})
    info["verified"] = f"every file's sha256 matches (tree {agent.tree_sha256[:16]})"
    info["signature"] = signature
    _print_mapping(f"agent bundle {args.bundle}", info)
    return 0


def _signature_of(bundle: Path, trust: str | None) -> str:
    """'unsigned', 'present (not checked)', or 'valid, key id ...' (a bad one is a UserError)."""
    from testbed.bundles.signing import SIG_FILE, load_public_key, verify_bundle_signature

    if trust is None:
        return "present (not checked; pass --trust PUB)" if (bundle / SIG_FILE).is_file() else "unsigned"
    return f"valid, key id {verify_bundle_signature(bundle, load_public_key(trust))}"


def cmd_keygen(args: argparse.Namespace) -> int:
    from testbed.bundles.signing import generate_key

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {args.out!r}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    keys = generate_key(out / "operator.key", out / "operator.pub", overwrite=args.force,
                        encoding="raw" if args.raw else "pem")
    if args.json:
        print(json.dumps({"private": str(keys.private), "public": str(keys.public), "key_id": keys.key_id}, indent=2))
    else:
        print(f"wrote {keys.private} (private, mode 0600) and {keys.public}; key id {keys.key_id}")
    return 0


def cmd_sign(args: argparse.Namespace) -> int:
    from testbed.bundles.signing import key_id, load_private_key, sign_bundle

    key = load_private_key(args.key)
    signed = [{"bundle": b, "signature": str(sign_bundle(b, key))} for b in args.bundles]
    kid = key_id(key)
    if args.json:
        print(json.dumps({"key_id": kid, "signed": signed}, indent=2))
    else:
        for s in signed:
            print(f"signed {s['bundle']}: {s['signature']} (key id {kid[:16]}...)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from testbed.rl.bench import format_table, run_bench

    res = run_bench(steps=args.steps, repeat=args.repeat, dataset_path=args.dataset,
                    include_d3rlpy=not args.no_d3rlpy, progress=not args.json)
    res["cav_inference"] = _cav_inference(str(agent_path(args.agent)) if args.agent else None)
    if args.json:
        print(json.dumps(res, default=str, indent=2))
        return 0
    print(format_table(res))
    inf = res["cav_inference"]
    print(f"CAV inference, encode + policy + decode ({inf['agent']}, {inf['objects']} objects, one thread, "
          f"{inf['calls']} calls): p50 {inf['p50_ms']:.3f} ms, p99 {inf['p99_ms']:.3f} ms, max {inf['max_ms']:.3f} ms "
          f"(target p99 <= 1 ms: {'pass' if inf['p99_ms'] <= 1.0 else 'FAIL'})")
    return 0


def _cav_inference(agent_path: str | None) -> dict:
    """Time the CAV's whole control step on a bundle (a real one, or an untrained one of the same shape)."""
    import tempfile

    import numpy as np
    import torch

    from testbed.rl.bundle import load_bundle, save_bundle
    from testbed.rl.driver import LocalAgentDriver, measure_inference
    from testbed.rl.td3bc import TD3BC, TD3BCConfig

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if agent_path:
            return {"agent": agent_path, **measure_inference(LocalAgentDriver(load_bundle(agent_path)))}
        rng = np.random.default_rng(0)
        obs = rng.normal(size=(1000, 36)).astype(np.float32)
        act = rng.normal(size=(1000, 3)).astype(np.float32)
        with tempfile.TemporaryDirectory(prefix="ldt-bench-agent-") as tmp:
            save_bundle(Path(tmp) / "agent", TD3BC.from_dataset(TD3BCConfig(), obs, act, 0), {"name": "untrained"})
            driver = LocalAgentDriver(load_bundle(Path(tmp) / "agent"))
            return {"agent": "untrained 36-256-256-3", **measure_inference(driver)}
    finally:
        torch.set_num_threads(threads)
