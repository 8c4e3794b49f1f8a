"""``ldt agents sweep``: the paper's lambda sweep over seeds (its Fig. 7), resumable, both cores.

Who does what: ``plan_sweep`` turns the settings into one run per (lambda,
seed), each a ``testbed.rl.train`` folder ``OUT/lambda-<l>/seed_<s>``;
``run_sweep`` trains the unfinished ones, ``jobs`` at a time in worker
processes (each owns its own SUMO world for the closed-loop evaluation:
libsumo allows one per process); ``collect_curves`` reads every learning
curve back and ``summarize`` gives, per lambda and step, the mean normalized
reward over seeds with its 95 % t-interval; ``plot_sweep`` draws it;
``choose_seed`` picks the seed ``ldt agents train`` bundles (fewest collisions, then reward).

Where the runs train (``testbed.executors``): ``jobs`` spawned processes here (the default), or Ray
tasks of one CPU each (``executor="ray"``, ``ldt agents sweep --executor ray [--address ADDR]``). A
Ray task may run on another host: it gets the dataset (stored once in Ray's object store) and the
run's folder as it is (its checkpoint), trains in a scratch folder, and returns the folder, which
lands in ``OUT/lambda-<l>/seed_<s>`` here; the progress then moves as runs end.

Resuming is the train module's: an interrupted run continues from its last
checkpoint, a finished one is read, not retrained. The closed-loop
evaluation starts every episode from the same saved traffic state
(``testbed.rl.env``), so the curves of all runs are comparable point by point.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from testbed.errors import UserError
from testbed.executors import EXECUTORS, Task, make_executor, pack_folder, require_ray, unpack_folder
from testbed.progress import JobProgress
from testbed.rl.dataset import TRAINING_WORLD_SEED_LIMIT as DATASET_SEED_LIMIT

#: the lambda grid: around the paper's choices (Fig. 7 names 0.05 best at intersection 1 and 0.5 at
#: intersection 2), about 2-2.5x apart, and 2.5, Fujimoto and Gu's default alpha
#: seconds a worker has to unwind after SIGTERM (write its checkpoint, remove SUMO's folder) before SIGKILL
STOP_GRACE_S = 20.0
DEFAULT_LAMBDAS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.5)
#: world seeds below this are training's: dataset recording, training-time evaluation, seed selection
#: (the HiL matrix uses seeds from here on: testbed.drive.protocol.HIL_SEED_MIN)
TRAINING_WORLD_SEED_LIMIT = DATASET_SEED_LIMIT
#: the traffic seed of the training-time closed-loop evaluation (episode seeds 0..episodes-1 in it)
DEFAULT_EVAL_WORLD_SEED = 0
#: the training-time evaluation's traffic (testbed.rl.env.DEFAULT_EVAL_TRAFFIC, kept here so that the
#: CLI's parser does not import the environment) and the modes allowed (testbed.twin.replay.TRAFFIC_MODES)
EVAL_TRAFFIC = "replay"
EVAL_TRAFFIC_MODES = ("replay", "reactive")
SUMMARY_FILE = "sweep_summary.csv"
CURVES_FILE = "sweep_curves.csv"
PLOT_FILE = "sweep.png"
#: what a sweep folder is: its settings, intersection and direction (read by ``select-lambda``)
SWEEP_FILE = "sweep.json"
SELECTION_CSV = "lambda_selection.csv"
SELECTION_MD = "lambda_selection.md"
FIG7_FILE = "fig7.png"
FORMS = ("raw", "normalized")
#: the paper's choices (Fig. 7, in its Eq. 9's raw form): lambda per intersection
PAPER_LAMBDA = {"intersection-1": 0.05, "intersection-2": 0.5}
#: what the paper prints for its Fig. 7 (each value with its sentence; ``paper_fig7``)
PAPER_FIG7_FILE = Path(__file__).with_name("paper_figures.yaml")


@dataclass(frozen=True)
class PaperFig7:
    """The paper's printed converged values of Fig. 7 and the panels it prints none for."""

    converged: tuple[dict[str, Any], ...]
    not_printed: tuple[dict[str, Any], ...]

    def value(self, intersection: str, form: str) -> dict[str, Any] | None:
        return next((c for c in self.converged if c["intersection"] == intersection and c["form"] == form), None)

    def missing(self, intersection: str) -> dict[str, Any] | None:
        return next((n for n in self.not_printed if n["intersection"] == intersection), None)


def paper_fig7(path: str | Path = PAPER_FIG7_FILE) -> PaperFig7:
    """The paper's Fig. 7 values from ``path``; a malformed file is refused naming its key."""
    from testbed.config import read_yaml

    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict) or set(data) != {"converged", "not_printed"}:
        raise UserError(f"{path}: expected the keys converged and not_printed")
    kinds = {"converged": {"figure": str, "intersection": str, "form": str, "lambda": float,
                           "normalized_reward": float, "text": str},
             "not_printed": {"figure": str, "intersection": str, "why": str}}
    out: dict[str, list[dict[str, Any]]] = {}
    for section, keys in kinds.items():
        out[section] = []
        for i, item in enumerate(data[section] or []):
            where = f"{path}: {section}[{i}]"
            if not isinstance(item, dict):
                raise UserError(f"{where}: expected a mapping")
            bad = sorted(set(item) ^ set(keys))
            if bad:
                raise UserError(f"{where}.{bad[0]}: {'unknown key' if bad[0] in item else 'missing'}")
            for k, t in keys.items():
                ok = isinstance(item[k], (int, float)) and not isinstance(item[k], bool) if t is float \
                    else isinstance(item[k], t)
                if not ok:
                    raise UserError(f"{where}.{k}: {item[k]!r} is not {t.__name__}")
            if section == "converged" and item["form"] not in FORMS:
                raise UserError(f"{where}.form: {item['form']!r} (allowed: {', '.join(FORMS)})")
            out[section].append(dict(item))
    return PaperFig7(tuple(out["converged"]), tuple(out["not_printed"]))


@dataclass(frozen=True)
class SweepSpec:
    """One sweep: the settings every run shares."""

    dataset: str
    out_dir: str
    lambdas: tuple[float, ...] = DEFAULT_LAMBDAS
    seeds: tuple[int, ...] = tuple(range(10))
    #: gradient steps per run and the learning-curve cadence (the paper: 20,000 and 400)
    steps: int = 20000
    eval_every: int = 400
    #: closed-loop episodes per evaluation point (same starts at every point)
    episodes: int = 5
    density: str = "mixed"
    #: "raw" (the paper's eq. 9 as printed, lambda_eff = lambda) or "normalized" (lambda / mean|Q|, Fujimoto and Gu)
    form: str = "raw"
    #: runs side by side (each is one process with one torch thread and one SUMO world)
    jobs: int = 2
    #: hidden layer widths of the actor and of each critic (TD3BCConfig.hidden_sizes)
    hidden_sizes: tuple[int, ...] = (256, 256)
    #: hidden layer widths of each critic (TD3BCConfig.critic_hidden_sizes; None: as the actor's)
    critic_hidden_sizes: tuple[int, ...] | None = None
    #: TD3BCConfig.engine: "reference" (autograd) or "fast" (hand-written passes, same steps)
    engine: str = "reference"
    #: world (traffic) seed of the closed-loop evaluation, < TRAINING_WORLD_SEED_LIMIT; its episodes are
    #: episode seeds 0..episodes-1, recorded in run.json, every curve row and the bundle manifest
    eval_world_seed: int = DEFAULT_EVAL_WORLD_SEED
    #: the route the closed-loop evaluation drives and the seed is selected on, as its key (``S2C-right``,
    #: ``testbed.rl.lanes.Route.key``); None: the dataset's movement from the twin's default approach.
    #: The bundle's manifest records it (``approach``, ``route``): a CAV on another approach refuses it.
    route: str | None = None
    #: the twin the evaluation drives, as ``testbed.twin.folder.twin_ref`` gives it (a twin folder's
    #: ``twin.yaml``); None: the dataset's intersection by name (a shipped twin)
    twin: str | None = None
    #: the evaluation's traffic: "replay" (the paper's HiL: world ``eval_world_seed``'s cached recording
    #: replayed around the ego) or "reactive" (SUMO's drivers); recorded with the seeds
    eval_traffic: str = EVAL_TRAFFIC

    def evaluation_seeds(self) -> dict[str, Any]:
        """The training-time evaluation's traffic, as run.json and the manifest record it."""
        return {"eval_world_seed": int(self.eval_world_seed), "episode_seeds": list(range(self.episodes)),
                "density": self.density, "traffic": self.eval_traffic,
                "rule": f"training-time evaluation and seed selection use world seeds < {TRAINING_WORLD_SEED_LIMIT}; "
                        f"the HiL matrix uses seeds >= {TRAINING_WORLD_SEED_LIMIT}"}


@dataclass(frozen=True)
class SweepRun:
    lambda_: float
    seed: int
    folder: Path


def plan_sweep(spec: SweepSpec) -> list[SweepRun]:
    """Every (lambda, seed) of the sweep with its folder, lambdas outermost."""
    if not spec.lambdas or not spec.seeds:
        raise UserError("sweep: give at least one lambda and one seed")
    if any(not (lam > 0 and math.isfinite(lam)) for lam in spec.lambdas):
        raise UserError(f"sweep: lambdas must be positive numbers, got {list(spec.lambdas)}")
    if len(set(spec.lambdas)) != len(spec.lambdas) or len(set(spec.seeds)) != len(spec.seeds):
        raise UserError("sweep: lambdas and seeds must not repeat")
    if spec.jobs < 1:
        raise UserError(f"sweep: jobs must be >= 1, got {spec.jobs}")
    check_training_world_seed(spec.eval_world_seed, "--eval-seed")
    if spec.eval_traffic not in EVAL_TRAFFIC_MODES:
        raise UserError(f"sweep: evaluation traffic {spec.eval_traffic!r}; allowed: {', '.join(EVAL_TRAFFIC_MODES)}")
    if spec.episodes < 1:
        raise UserError(f"sweep: episodes must be >= 1, got {spec.episodes}")
    out = Path(spec.out_dir)
    return [SweepRun(float(lam), int(s), out / f"lambda-{lam:g}" / f"seed_{s}") for lam in spec.lambdas
            for s in spec.seeds]


def check_training_world_seed(seed: Any, what: str = "world seed") -> int:
    """``seed`` as an int, refused unless ``0 <= seed < TRAINING_WORLD_SEED_LIMIT``: training's traffic is
    disjoint from the HiL matrix's (seeds from the limit on), so an agent is never judged on the traffic
    it was selected on."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < TRAINING_WORLD_SEED_LIMIT:
        raise UserError(f"{what} {seed!r}: training uses world seeds 0..{TRAINING_WORLD_SEED_LIMIT - 1}; seeds from "
                        f"{TRAINING_WORLD_SEED_LIMIT} on are the HiL matrix's")
    return int(seed)


def _dataset_target(dataset: str) -> tuple[str, str]:
    """(intersection, direction) the dataset was built for, from its metadata."""
    from testbed.rl.dataset import load_dataset

    meta = load_dataset(dataset).meta
    return str(meta.get("intersection")), str(meta.get("direction"))


def run_one(spec: SweepSpec, run: SweepRun, intersection: str, direction: str) -> dict[str, Any]:
    """Train (or finish) one run with the closed-loop evaluation; returns its final figures."""
    if _worker_stopping:
        # the pool hands a worker the next queued run after the one a stop signal unwound
        raise KeyboardInterrupt("the sweep is stopping: this run was queued, not started")
    from testbed.rl.env import close_cached_envs, evaluate_policy, local_range_facts
    from testbed.rl.lanes import resolve_route
    from testbed.rl.td3bc import TD3BCConfig
    from testbed.rl.train import train

    intersection = spec.twin or intersection
    route = resolve_route(intersection, spec.route, direction)

    def evaluate(act: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
        res = evaluate_policy(act, intersection, direction=direction, episodes=spec.episodes,
                              seed=spec.eval_world_seed, density=spec.density, route=route.key,
                              traffic=spec.eval_traffic)
        out = {k: v for k, v in res.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        return out | {"eval_world_seed": float(spec.eval_world_seed)}

    seeds = spec.evaluation_seeds()
    # the range its evaluation drives (EnvConfig's default): in run.json too, so that a run begun in
    # another range (before 2026-12-21: around the RSU) is refused on resume rather than mixed
    local_range = local_range_facts(intersection)
    try:
        result = train(spec.dataset, run.folder, lambda_=run.lambda_, form=spec.form, seed=run.seed, steps=spec.steps,
                       eval_every=spec.eval_every, evaluate=evaluate, progress=False, resume=True, threads=1,
                       config=TD3BCConfig(hidden_sizes=spec.hidden_sizes, critic_hidden_sizes=spec.critic_hidden_sizes,
                                          engine=spec.engine),
                       run_fields={"evaluation": seeds, "local_range": local_range},
                       manifest_fields={"approach": route.approach, "route": route.key,
                                        "evaluation": {"seeds": seeds,
                                                       "selection_world_seed": int(spec.eval_world_seed),
                                                       "local_range": local_range}})
    finally:
        # the evaluation's world (its SUMO folder) ends with the run: a worker the sweep stops
        # unwinds through here, but did not reach atexit's close (the pool signals it again and
        # kills it after STOP_GRACE_S); tests/rl/test_sweep.py's SIGTERM test found its folder left
        close_cached_envs()
    return {"lambda": run.lambda_, "seed": run.seed, **{k: v for k, v in result.final.items()
                                                        if isinstance(v, (int, float))}}


#: set in a worker by the first SIGTERM or Ctrl-C (``worker_init``); ``run_one`` then starts no run
_worker_stopping = False


def _stop_worker(signum, frame) -> None:  # noqa: ANN001
    global _worker_stopping
    _worker_stopping = True
    raise KeyboardInterrupt(f"signal {signum}")


def worker_threads() -> None:
    """One torch thread in this process: two runs on two cores beat one run with two threads (small
    networks). What a Ray worker gets (Ray keeps its own signal handling there)."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def worker_init() -> None:
    """Set up a worker process of a sweep or an experiment matrix: one torch thread, Ctrl-C and
    SIGTERM unwind it (its files and SUMO folder cleaned up), and it dies with its parent."""
    worker_threads()
    # SIGTERM from the sweep (or from Linux when the sweep process dies, even by SIGKILL) unwinds
    # the run like Ctrl-C: the checkpoint of the last evaluation stays, SUMO's run folder is removed.
    # The pool catches that KeyboardInterrupt as the run's result and gives the worker its next
    # queued run: the flag makes that one refuse to start
    signal.signal(signal.SIGTERM, _stop_worker)
    signal.signal(signal.SIGINT, _stop_worker)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _finished(run: SweepRun, steps: int) -> bool:
    curve = run.folder / "learning_curve.csv"
    if not curve.is_file() or not (run.folder / "bundle" / "manifest.json").is_file():
        return False
    with curve.open() as f:
        rows = list(csv.DictReader(f))
    return bool(rows) and int(float(rows[-1]["step"])) >= steps


#: seconds between two reads of the runs' learning curves for the progress bar
PROGRESS_POLL_S = 2.0


def steps_done(folder: Path, steps: int) -> int:
    """The gradient steps a run has done, from its learning curve's last row (0 before its first row; a
    finished run: ``steps``). Reads only the file's header and its last line: cheap enough to poll."""
    path = folder / "learning_curve.csv"
    try:
        with path.open("rb") as f:
            header = f.readline().decode("utf-8", "replace").strip().split(",")
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            tail = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return 0
    if "step" not in header:
        return 0
    i = header.index("step")
    for line in reversed(tail):
        cells = line.split(",")
        if len(cells) == len(header):  # a whole row (the header itself, or a row cut mid-write, is skipped)
            try:
                return min(int(float(cells[i])), steps)
            except ValueError:
                return 0
    return 0


class StepCounter:
    """Gradient steps done over the runs of a sweep, read from their learning curves (``steps_done``)."""

    def __init__(self, planned: Sequence[tuple[SweepSpec, SweepRun]]) -> None:
        self.planned = list(planned)
        self.total = sum(sp.steps for sp, _ in self.planned)
        self._last: dict[Path, int] = {}

    def done(self) -> int:
        n = 0
        for sp, r in self.planned:
            # a resumed run rewrites the rows after its checkpoint: its count never goes back on the bar
            self._last[r.folder] = max(self._last.get(r.folder, 0), steps_done(r.folder, sp.steps))
            n += self._last[r.folder]
        return n

    def runs_text(self) -> str:
        finished = sum(self._last.get(r.folder, 0) >= sp.steps for sp, r in self.planned)
        return f"{finished}/{len(self.planned)}"


#: seconds between two progress lines when stderr is not a terminal (a pipe, a log file)
PROGRESS_LINE_S = 10.0


class SweepProgress(JobProgress):
    """The sweep's progress: gradient steps over every run (``StepCounter``; a run's count moves at each of
    its evaluation points), so it moves within a run and the estimate is of the time left, not of the runs
    left. It is ``testbed.progress``'s display: a bar on a terminal, else a stderr line every
    ``PROGRESS_LINE_S`` (``ldt agents sweep 2>&1 | tee log`` shows the sweep moving, not only its end).

    A resumed sweep counts only the steps of this start, so the linear estimate of the time left is not
    flattered by the steps its checkpoints already hold; those are named in the step text.
    """

    def __init__(self, counter: StepCounter, label: str, **kw: Any) -> None:
        self.counter = counter
        self.before = counter.done()
        kw.setdefault("every_s", PROGRESS_LINE_S)
        super().__init__(f"sweep {label}", total=counter.total - self.before, unit="steps", **kw)
        self.update(0, self._step_text())

    def _step_text(self) -> str:
        resumed = f", resumed after {self.before} of {self.counter.total} steps" if self.before else ""
        return f"runs {self.counter.runs_text()} done{resumed}"

    def refresh(self) -> None:
        """Read the runs' learning curves again (``PROGRESS_POLL_S`` apart in the sweep's loop)."""
        done = self.counter.done() - self.before
        self.update(done, self._step_text())


def run_sweep(spec: SweepSpec, progress: bool = True, executor: str = "local",
              address: str | None = None) -> pd.DataFrame:
    """Train every unfinished run, ``spec.jobs`` at a time here or as Ray tasks (``executor="ray"`` at
    ``address``, None: a local Ray instance); returns the summary (see ``summarize``)."""
    return _run_specs([spec], progress, executor, address)[0]


def remote_run(spec: SweepSpec, run: SweepRun, intersection: str, direction: str, dataset: bytes,
               folder: bytes | None) -> bytes:
    """One run as a Ray task, on any host: the dataset's bytes and the run's folder so far (``folder``,
    packed; None: a new run) into a scratch folder of this worker, ``run_one`` there (it resumes from the
    folder's checkpoint), and the folder packed back. ``run.json`` keeps naming the driver's dataset."""
    worker_threads()
    with tempfile.TemporaryDirectory(prefix=f"ldt-task-{os.getpid()}-") as tmp:
        data = Path(tmp) / Path(spec.dataset).name
        data.write_bytes(dataset)
        here = Path(tmp) / "run"
        if folder is not None:
            unpack_folder(folder, here)
        run_one(dataclasses.replace(spec, dataset=str(data), out_dir=tmp), dataclasses.replace(run, folder=here),
                intersection, direction)
        meta = here / "run.json"
        if meta.is_file():  # train() records the dataset it read: the driver's path, not this scratch copy
            info = json.loads(meta.read_text(encoding="utf-8"))
            info["dataset"] = str(spec.dataset)
            meta.write_text(json.dumps(info, indent=2, sort_keys=True), encoding="utf-8")
        return pack_folder(here)


def _land_run(run: SweepRun, packed: bytes) -> None:
    """A remote run's folder into its place here, replacing what was there (the remote run resumed from it)."""
    import shutil

    tmp = run.folder.with_name(run.folder.name + ".landing")
    shutil.rmtree(tmp, ignore_errors=True)
    unpack_folder(packed, tmp)
    shutil.rmtree(run.folder, ignore_errors=True)
    tmp.rename(run.folder)


def _check_executor(executor: str, address: str | None) -> None:
    """A bad --executor / --address, or Ray not installed: one line, before any folder is made."""
    if executor not in EXECUTORS:
        raise UserError(f"--executor {executor!r}: allowed: {', '.join(EXECUTORS)}")
    if executor == "ray":
        require_ray()
    elif address is not None:
        raise UserError("--address applies to --executor ray only")


def _run_specs(specs: Sequence[SweepSpec], progress: bool, executor: str = "local",
               address: str | None = None) -> list[pd.DataFrame]:
    """Every unfinished run of every spec in one pool of ``specs[0].jobs`` workers (so the forms of a
    two-form sweep share the workers and their cached SUMO worlds), or as Ray tasks (``remote_run``),
    then each spec's outputs. A failed run stops the sweep (finished runs stay on disk); Ctrl-C,
    SIGTERM or a failed run stop the workers now (local: SIGTERM, then SIGKILL after ``STOP_GRACE_S``;
    every run keeps its last checkpoint; Ray: cancelled, a remote run's progress since it started lost)."""
    _check_executor(executor, address)
    targets = {sp.dataset: _dataset_target(sp.dataset) for sp in specs}
    planned = [(sp, r) for sp in specs for r in plan_sweep(sp)]
    todo = [(sp, r) for sp, r in planned if not _finished(r, sp.steps)]
    label = " + ".join(f"{len(sp.lambdas)} lambdas x {len(sp.seeds)} seeds ({sp.form})" for sp in specs)
    with SweepProgress(StepCounter(planned), label, enabled=progress) as bar:
        if todo:
            # local: fresh interpreters (spawn), no inherited SUMO or torch state
            with make_executor(executor, specs[0].jobs, address, pool="process", initializer=worker_init,
                               terminate_grace_s=STOP_GRACE_S, poll_s=PROGRESS_POLL_S) as ex:
                if ex.remote:
                    data = {d: ex.put(Path(d).read_bytes()) for d in targets}
                    tasks = [Task(str(r.folder), remote_run,
                                  (sp, r, *targets[sp.dataset], data[sp.dataset],
                                   pack_folder(r.folder) if r.folder.is_dir() else None)) for sp, r in todo]
                    ex.run(tasks, lambda t, v: _land_run(t.args[1], v), bar.refresh)
                else:
                    ex.run([Task(str(r.folder), run_one, (sp, r, *targets[sp.dataset])) for sp, r in todo],
                           lambda t, v: None, bar.refresh)
    summaries = []
    for sp in specs:
        intersection, direction = targets[sp.dataset]
        curves = collect_curves(sp)
        summary = summarize(curves)
        out = Path(sp.out_dir)
        (out / SWEEP_FILE).write_text(json.dumps({"intersection": intersection, "direction": direction,
                                                  "spec": _spec_json(sp)}, indent=2) + "\n")
        curves.to_csv(out / CURVES_FILE, index=False)
        summary.to_csv(out / SUMMARY_FILE, index=False)
        plot_sweep(summary, out / PLOT_FILE, title=f"TD3+BC lambda sweep: {intersection}, {direction} "
                   f"({sp.form} form, {len(sp.seeds)} seeds)", intersection=intersection, form=sp.form)
        summaries.append(summary)
    return summaries


def _spec_json(spec: SweepSpec) -> dict[str, Any]:
    d = dataclasses.asdict(spec)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def form_specs(spec: SweepSpec, forms: Sequence[str]) -> list[SweepSpec]:
    """One sweep per lambda form: ``spec`` itself for one form, else ``OUT/<form>`` each (raw first)."""
    forms = list(dict.fromkeys(forms))
    bad = [f for f in forms if f not in FORMS]
    if not forms or bad:
        raise UserError(f"--form {','.join(forms)}: allowed: {', '.join(FORMS)} (one, or both comma-separated)")
    if len(forms) == 1:
        return [dataclasses.replace(spec, form=forms[0])]
    forms = [f for f in FORMS if f in forms]
    return [dataclasses.replace(spec, form=f, out_dir=str(Path(spec.out_dir) / f)) for f in forms]


def run_form_sweeps(spec: SweepSpec, forms: Sequence[str], progress: bool = True, executor: str = "local",
                    address: str | None = None) -> list[dict[str, Any]]:
    """The sweep in each form (``form_specs``), then the lambda selection of each
    (``select_lambda``), written beside them: ``lambda_selection.csv`` / ``.md`` and the Fig. 7
    plot with the forms side by side (``fig7.png``). Resumable like ``run_sweep``, on either executor."""
    specs = form_specs(spec, forms)
    _check_executor(executor, address)
    for sp in specs:
        Path(sp.out_dir).mkdir(parents=True, exist_ok=True)
    _run_specs(specs, progress, executor, address)
    rows = selection_rows([sp.out_dir for sp in specs])
    write_selection(rows, Path(spec.out_dir), [sp.out_dir for sp in specs])
    return rows


def select_lambda(curves: pd.DataFrame, metric: str = "normalized_reward") -> tuple[float, pd.DataFrame]:
    """The paper's choice of lambda for one intersection and form: the highest converged ``metric``.

    Per lambda: each seed's converged value (``converged_per_seed``, the mean of its last
    ``CONVERGED_POINTS`` evaluation points), then their mean over seeds with a 95 % t-interval
    (``seeds``, ``mean``, ``sd``, ``ci95_low``, ``ci95_high``). Returns (the lambda of the highest
    mean, that table by lambda); a tie goes to the smaller lambda (more behaviour cloning)."""
    if metric not in curves.columns:
        raise UserError(f"sweep: the learning curves have no {metric!r} column (was the evaluation off?)")
    rows = []
    for lam in sorted(curves["lambda_sweep"].unique()):
        v = converged_per_seed(curves, lam, metric).to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        n = len(v)
        mean = float(v.mean()) if n else math.nan
        sd = float(v.std(ddof=1)) if n > 1 else math.nan
        half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)) if n > 1 else math.nan
        rows.append({"lambda": float(lam), "seeds": n, "mean": mean, "sd": sd, "ci95_low": mean - half,
                     "ci95_high": mean + half})
    table = pd.DataFrame(rows).set_index("lambda")
    if table["mean"].notna().sum() == 0:
        raise UserError(f"sweep: no finite converged {metric} for any lambda")
    best = table["mean"].idxmax()  # first (smallest lambda) of equal maxima
    return float(best), table


def _read_sweep(folder: str | Path) -> tuple[dict[str, Any], pd.DataFrame]:
    folder = Path(folder)
    meta_path, curves_path = folder / SWEEP_FILE, folder / CURVES_FILE
    if not meta_path.is_file() or not curves_path.is_file():
        raise UserError(f"{folder}: not a finished sweep folder (no {SWEEP_FILE} or {CURVES_FILE}); run "
                        "ldt agents sweep into it first")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except ValueError as e:
        raise UserError(f"{meta_path}: not valid JSON ({e})") from None
    return meta, pd.read_csv(curves_path)


def sweep_folders(folder: str | Path) -> list[Path]:
    """The sweep folders under ``folder``: itself (one form) or its ``raw`` / ``normalized`` sub-folders."""
    folder = Path(folder)
    if (folder / SWEEP_FILE).is_file():
        return [folder]
    subs = [folder / f for f in FORMS if (folder / f / SWEEP_FILE).is_file()]
    if not subs:
        raise UserError(f"{folder}: holds no sweep ({SWEEP_FILE}, or raw/ and normalized/ holding one)")
    return subs


def selection_rows(folders: Sequence[str | Path]) -> list[dict[str, Any]]:
    """One row per sweep folder (an intersection in one form): the selected lambda and its converged
    value, the paper's lambda for that intersection and its converged value here, and whether the
    paper's lambda lies within the selected one's 95 % interval (then this sweep cannot tell them apart)."""
    rows = []
    for folder in folders:
        meta, curves = _read_sweep(folder)
        best, table = select_lambda(curves)
        spec = meta.get("spec", {})
        inter = str(meta.get("intersection"))
        paper = PAPER_LAMBDA.get(inter)
        b = table.loc[best]
        row = {"intersection": inter, "direction": meta.get("direction"), "form": spec.get("form"),
               "seeds": int(b["seeds"]), "steps": spec.get("steps"), "episodes": spec.get("episodes"),
               "eval_world_seed": spec.get("eval_world_seed", DEFAULT_EVAL_WORLD_SEED),
               # a sweep made before the option evaluated among SUMO's reactive drivers
               "eval_traffic": spec.get("eval_traffic", "reactive"),
               "lambdas": ",".join(f"{x:g}" for x in table.index),
               "selected_lambda": best, "selected_mean": float(b["mean"]), "selected_ci95_low": float(b["ci95_low"]),
               "selected_ci95_high": float(b["ci95_high"]), "paper_lambda": paper}
        if paper is not None and paper in table.index:
            pb = table.loc[paper]
            lo, hi = float(b["ci95_low"]), float(b["ci95_high"])
            # the same lambda: within; one seed (no interval): unknown
            within = True if paper == best else (bool(lo <= pb["mean"] <= hi) if math.isfinite(lo) else None)
            row |= {"paper_lambda_mean": float(pb["mean"]), "paper_lambda_ci95_low": float(pb["ci95_low"]),
                    "paper_lambda_ci95_high": float(pb["ci95_high"]), "paper_within_selected_ci": within}
        else:
            row |= {"paper_lambda_mean": math.nan, "paper_lambda_ci95_low": math.nan,
                    "paper_lambda_ci95_high": math.nan, "paper_within_selected_ci": None}
        conv = convergence(summarize(curves))
        row |= {"converged": conv.converged, "converged_why": conv.why}
        row["folder"] = str(folder)
        rows.append(row)
    return rows


def _fmt_ci(mean: float, lo: float, hi: float) -> str:
    if not math.isfinite(mean):
        return "-"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{mean:.3f} (1 seed)"
    return f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"


def _converged_cell(r: dict[str, Any]) -> str:
    if "converged" not in r or r["converged"] is None:
        return "-"
    return "yes" if r["converged"] else f"no: {r.get('converged_why', '')}"


def selection_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The selection table as Markdown: ours beside the paper's lambda, per intersection and form."""
    lines = [f"| intersection | form | selected lambda | reward, last {CONVERGED_POINTS} points | paper's lambda | "
             f"reward at paper's lambda, last {CONVERGED_POINTS} points | paper's within the selected's 95 % interval "
             "| seeds x steps | converged (the rule) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        within = {True: "yes", False: "no", None: "- (1 seed)"}[r["paper_within_selected_ci"]]
        if r["paper_lambda"] is not None and r["paper_lambda"] == r["selected_lambda"]:
            within = "the same lambda"
        paper = "-" if r["paper_lambda"] is None else f"{r['paper_lambda']:g}"
        lines.append(f"| {r['intersection']} | {r['form']} | {r['selected_lambda']:g} | "
                     f"{_fmt_ci(r['selected_mean'], r['selected_ci95_low'], r['selected_ci95_high'])} | {paper} | "
                     f"{_fmt_ci(r['paper_lambda_mean'], r['paper_lambda_ci95_low'], r['paper_lambda_ci95_high'])} | "
                     f"{within} | {r['seeds']} x {r['steps']} | {_converged_cell(r)} |")
    return "\n".join(lines) + "\n"


def write_selection(rows: Sequence[dict[str, Any]], out: Path, folders: Sequence[str | Path]) -> dict[str, Path]:
    """``lambda_selection.csv``, ``lambda_selection.md`` and ``fig7.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(list(rows)).to_csv(out / SELECTION_CSV, index=False)
    (out / SELECTION_MD).write_text(
        "Lambda per intersection, selected as the paper does (the highest converged normalized reward: each "
        f"seed's mean over its last {CONVERGED_POINTS} evaluation points, then the mean over seeds with a 95 % "
        "t-interval), beside the paper's (0.05 at RSU #1, 0.5 at RSU #2, raw form). Those values are converged "
        "only where the last column says so (`sweep.convergence`: at least "
        f"{CONVERGED_MIN_POINTS} points after step 0, the last {CONVERGED_POINTS} points' mean within their 95 % "
        f"interval of the {CONVERGED_POINTS} before); elsewhere they are the runs' final values.\n\n"
        + selection_markdown(rows), encoding="utf-8")
    plot_fig7(folders, out / FIG7_FILE)
    return {"csv": out / SELECTION_CSV, "md": out / SELECTION_MD, "plot": out / FIG7_FILE}


def plot_fig7(folders: Sequence[str | Path], path: str | Path) -> Path:
    """The paper's Fig. 7 for every sweep folder: one row per intersection, one column per form (raw
    left, normalized right), mean normalized reward per lambda against steps with its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = []
    for folder in folders:
        meta, curves = _read_sweep(folder)
        entries.append((str(meta.get("intersection")), str(meta.get("spec", {}).get("form")), summarize(curves)))
    inters = list(dict.fromkeys(e[0] for e in entries))
    forms = [f for f in FORMS if any(e[1] == f for e in entries)] or list(dict.fromkeys(e[1] for e in entries))
    fig, axes = plt.subplots(len(inters), len(forms), figsize=(6.2 * len(forms), 3.8 * len(inters)), dpi=110,
                             squeeze=False, sharey="row")
    for inter, form, summary in entries:
        ax = axes[inters.index(inter)][forms.index(form)]
        _draw_curves(ax, summary)
        _draw_paper(ax, inter, form)
        paper = PAPER_LAMBDA.get(inter)
        ax.set_title(f"{inter}, {form} form" + (f" (paper: lambda {paper:g}, raw)" if paper else "")
                     + f"\n{convergence(summary).title(75)}", fontsize=8)
    for i, inter in enumerate(inters):
        for j, form in enumerate(forms):
            if not any(e[0] == inter and e[1] == form for e in entries):
                axes[i][j].set_axis_off()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def collect_curves(spec: SweepSpec) -> pd.DataFrame:
    """Every run's learning curve, with its lambda and seed, as one table (runs not started are absent)."""
    frames = []
    for run in plan_sweep(spec):
        path = run.folder / "learning_curve.csv"
        if path.is_file():
            df = pd.read_csv(path)
            df.insert(0, "seed", run.seed)
            df.insert(0, "lambda_sweep", run.lambda_)
            frames.append(df)
    if not frames:
        raise UserError(f"sweep: no learning curves under {spec.out_dir}")
    return pd.concat(frames, ignore_index=True)


def summarize(curves: pd.DataFrame, metric: str = "normalized_reward") -> pd.DataFrame:
    """Per lambda and step: seeds, mean, sd and the 95 % t-interval of the mean of ``metric``."""
    if metric not in curves.columns:
        raise UserError(f"sweep: the learning curves have no {metric!r} column (was the evaluation off?)")
    rows = []
    for (lam, step), g in curves.groupby(["lambda_sweep", "step"], sort=True):
        v = g[metric].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        n = len(v)
        mean = float(v.mean()) if n else math.nan
        sd = float(v.std(ddof=1)) if n > 1 else math.nan
        half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)) if n > 1 else math.nan
        rows.append({"lambda": lam, "step": int(step), "seeds": n, "mean": mean, "sd": sd,
                     "ci95_low": mean - half, "ci95_high": mean + half})
    return pd.DataFrame(rows)


#: evaluation points averaged for a run's converged value
CONVERGED_POINTS = 5


#: the converged rule's evaluation points after step 0: the last window of ``CONVERGED_POINTS`` and the window
#: before it, disjoint and apart from the start (the paper: 50 points, every 400 of 20,000 steps)
CONVERGED_MIN_POINTS = 2 * CONVERGED_POINTS


@dataclass(frozen=True)
class Convergence:
    """Whether a sweep's curves meet the converged rule (``convergence``), and why (not)."""

    converged: bool
    why: str
    per_lambda: dict[float, str]

    def title(self, width: int = 90) -> str:
        """The words a plot's title may use: "converged" only when the rule holds (wrapped at ``width``)."""
        import textwrap

        text = (f"not converged: {self.why}" if not self.converged else
                f"converged (every lambda's mean of its last {CONVERGED_POINTS} points within their 95 % interval "
                f"of the {CONVERGED_POINTS} before)")
        return "\n".join(textwrap.wrap(text, width))


def convergence(summary: pd.DataFrame) -> Convergence:
    """The converged rule, on ``summarize``'s table (mean over seeds per lambda and step).

    A lambda's curve has converged when it has at least ``CONVERGED_MIN_POINTS`` evaluation points
    after step 0 and the mean of its last ``CONVERGED_POINTS`` points (the converged value the
    selection uses, ``converged_per_seed``) differs from the mean of the ``CONVERGED_POINTS``
    before by no more than the last window's mean 95 % half-width: the curve no longer moves by
    more than its own spread over seeds. One seed has no interval, so it cannot show it. The
    sweep has converged when every lambda has; short runs (800 steps at 400 per point: 2 points)
    never have."""
    per: dict[float, str] = {}
    for lam, g in summary.groupby("lambda", sort=True):
        g = g[g["step"] > 0].sort_values("step")
        n = len(g)
        if n < CONVERGED_MIN_POINTS:
            per[float(lam)] = f"{n} evaluation points after step 0 (the rule needs {CONVERGED_MIN_POINTS})"
            continue
        last, before = g.tail(CONVERGED_POINTS), g.iloc[-2 * CONVERGED_POINTS:-CONVERGED_POINTS]
        half = float(((last["ci95_high"] - last["ci95_low"]) / 2).mean())
        moved = abs(float(last["mean"].mean()) - float(before["mean"].mean()))
        if not math.isfinite(half):
            per[float(lam)] = "one seed: no interval to judge the last points against"
        elif moved > half:
            per[float(lam)] = f"its mean still moves ({moved:.3g} between the last two windows, interval +-{half:.3g})"
        else:
            per[float(lam)] = ""
    bad = {lam: w for lam, w in per.items() if w}
    if not per:
        return Convergence(False, "no curve", per)
    if not bad:
        return Convergence(True, "", per)
    lam, why = next(iter(bad.items()))
    if len(bad) == len(per) and len(set(bad.values())) == 1:
        return Convergence(False, why if len(per) == 1 else f"every lambda: {why}", per)
    more = f" (and {len(bad) - 1} more lambdas)" if len(bad) > 1 else ""
    return Convergence(False, f"lambda {lam:g}: {why}{more}", per)


def converged_per_seed(curves: pd.DataFrame, lambda_: float, metric: str = "normalized_reward") -> pd.Series:
    """Per seed of one lambda: the mean ``metric`` of its last ``CONVERGED_POINTS`` evaluation points."""
    runs = curves[curves["lambda_sweep"] == lambda_].sort_values("step")
    return runs.groupby("seed").tail(CONVERGED_POINTS).groupby("seed")[metric].mean()


#: the figures ``choose_seed`` ranks seeds by, in order: fewer collisions first, then more reward
CHOICE_METRICS = ("collisions", "normalized_reward")


def choose_seed(curves: pd.DataFrame, lambda_: float) -> tuple[int, pd.DataFrame]:
    """The seed of one lambda to bundle, and the per-seed figures it was chosen on.

    Seeds are ranked by their converged collisions per episode (``converged_per_seed``: the mean
    over the last ``CONVERGED_POINTS`` evaluation points) first, fewest wins, and by converged
    normalized reward only among seeds with equally few: safety is one weighted term of the
    reward, so a seed that clips the parked car in every other episode can still have the best
    reward, and reward alone would ship it. The figures are the sweep's own closed-loop
    evaluation episodes (``SweepSpec.episodes``, episode seeds from 0), never the episodes the
    bundle is judged on afterwards. A remaining tie goes to the lowest seed, so the choice is
    reproducible."""
    missing = [m for m in CHOICE_METRICS if m not in curves.columns]
    if missing:
        raise UserError(f"sweep: the learning curves have no {', '.join(missing)} column (was the evaluation off?)")
    per_seed = pd.DataFrame({m: converged_per_seed(curves, lambda_, m) for m in CHOICE_METRICS})
    if per_seed.empty:
        raise UserError(f"sweep: no learning curve of lambda {lambda_:g}")
    if per_seed.isna().any().any():
        bad = sorted(int(s) for s in per_seed.index[per_seed.isna().any(axis=1)])
        raise UserError(f"sweep: seeds {bad} of lambda {lambda_:g} have no converged collisions or reward")
    # the collision means average whole counts over the same episodes: rounding removes summation-order noise
    ranked = per_seed.assign(_c=per_seed["collisions"].round(9), _r=-per_seed["normalized_reward"],
                             _s=per_seed.index).sort_values(["_c", "_r", "_s"])
    return int(ranked.index[0]), per_seed


def final_table(summary: pd.DataFrame, last_points: int = CONVERGED_POINTS) -> pd.DataFrame:
    """Per lambda: the mean over the last ``last_points`` evaluation points (the converged value)."""
    out = []
    for lam, g in summary.groupby("lambda", sort=True):
        tail = g.sort_values("step").tail(last_points)
        out.append({"lambda": lam, "seeds": int(tail["seeds"].min()), "final_mean": float(tail["mean"].mean()),
                    "final_ci95_low": float(tail["ci95_low"].mean()),
                    "final_ci95_high": float(tail["ci95_high"].mean())})
    return pd.DataFrame(out)


def plot_sweep(summary: pd.DataFrame, path: str | Path, title: str = "TD3+BC lambda sweep",
               intersection: str | None = None, form: str | None = None) -> Path:
    """Mean normalized reward per lambda against training steps, 95 % interval shaded (Fig. 7)."""
    import matplotlib.pyplot as plt

    fig = sweep_figure(summary, title, intersection, form)
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


#: the lambdas a sweep is likely to hold, each with its own colour in every panel and figure, so that
#: the raw and normalized panels of Fig. 7 (and two intersections' rows) can be read across
_COLOURED_LAMBDAS = (0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.5, 5.0, 10.0)


def lambda_colour(lam: float) -> Any:
    """The colour of ``lam`` in every sweep figure: tab20's, by its place among the usual lambdas
    (the nearest on a log scale for another value)."""
    import matplotlib

    place = int(np.argmin([abs(math.log(lam / c)) for c in _COLOURED_LAMBDAS]))
    return matplotlib.colormaps["tab20"](2 * (place % 10) + place // 10)


def _draw_curves(ax, summary: pd.DataFrame) -> None:
    """Each lambda's mean over seeds and its band, the 95 % t-interval of that mean over seeds, named in the
    legend once (the bands share one entry: the interval is of the same kind for every lambda)."""
    seeds = summary["seeds"].max() if len(summary) else 0
    for i, (lam, g) in enumerate(summary.groupby("lambda", sort=True)):
        g = g.sort_values("step")
        n = int(g["seeds"].min())
        line, = ax.plot(g["step"], g["mean"], color=lambda_colour(float(lam)),
                        label=f"lambda = {lam:g} (mean of {n} seed{'s' * (n != 1)})")
        ax.fill_between(g["step"], g["ci95_low"], g["ci95_high"], color=line.get_color(), alpha=0.2, linewidth=0,
                        label=f"95 % t-interval of the mean over seeds ({seeds} seeds)" if i == 0 else None)
    ax.set_xlabel("training step")
    ax.set_ylabel("normalized reward (mean per-step reward, 0-1)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _draw_paper(ax, intersection: str | None, form: str | None, paper: PaperFig7 | None = None) -> None:
    """The paper's printed converged value for this intersection and form (a dotted line with its legend entry),
    or a note that it prints none."""
    if intersection is None:
        return
    paper = paper or paper_fig7()
    v = paper.value(intersection, form or "")
    if v is not None:
        ax.axhline(v["normalized_reward"], ls=":", lw=1.4, color="black", gid="paper",
                   label=f"paper {v['figure']}: lambda {v['lambda']:g} converges around {v['normalized_reward']:g}")
        ax.legend(fontsize=7)
        return
    other = next((c for c in paper.converged if c["intersection"] == intersection), None)
    missing = paper.missing(intersection)
    note = (f"paper {other['figure']}: its value is of the {other['form']} form" if other else
            f"paper {missing['figure']}: {missing['why']}" if missing else "paper: no value printed")
    ax.text(0.01, 0.01, note, transform=ax.transAxes, fontsize=6.5, color="#555", va="bottom", gid="paper-note")


def sweep_figure(summary: pd.DataFrame, title: str = "TD3+BC lambda sweep", intersection: str | None = None,
                 form: str | None = None):
    """``plot_sweep``'s Figure: the curves, the named band, the paper's printed value for ``intersection`` and
    ``form`` (or a note that it prints none), and a title that says converged only by the rule."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.4), dpi=120)
    _draw_curves(ax, summary)
    _draw_paper(ax, intersection, form)
    ax.set_title(f"{title}\n{convergence(summary).title()}", fontsize=9)
    fig.tight_layout()
    return fig


def parse_floats(text: str, what: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{what}: expected comma-separated numbers, got {text!r}") from None


def seeds_of(count_or_list: str | int | Sequence[int]) -> tuple[int, ...]:
    """``10`` -> seeds 0..9; ``"3,5,8"`` -> those seeds."""
    if isinstance(count_or_list, int):
        return tuple(range(count_or_list))
    text = str(count_or_list)
    try:
        if "," in text:
            return tuple(int(x) for x in text.split(",") if x.strip())
        n = int(text)
    except ValueError:
        raise UserError(f"--seeds: expected a count or comma-separated seeds, got {text!r}") from None
    if n < 1:
        raise UserError(f"--seeds: expected at least 1, got {n}")
    return tuple(range(n))
