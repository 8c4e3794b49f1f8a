"""``ldt agents sweep``: the paper's lambda sweep over seeds (its Fig. 7), resumable, both cores.

Who does what: ``plan_sweep`` turns the settings into one run per (lambda,
seed), each a ``testbed.rl.train`` folder ``OUT/lambda-<l>/seed_<s>``;
``run_sweep`` trains the unfinished ones, ``jobs`` at a time in worker
processes (each owns its own SUMO world for the closed-loop evaluation:
libsumo allows one per process); ``collect_curves`` reads every learning
curve back and ``summarize`` gives, per lambda and step, the mean normalized
reward over seeds with its 95 % t-interval; ``plot_sweep`` draws it;
``choose_seed`` picks the seed ``ldt agents train`` bundles (fewest collisions, then reward).

Resuming is the train module's: an interrupted run continues from its last
checkpoint, a finished one is read, not retrained. The closed-loop
evaluation starts every episode from the same saved traffic state
(``testbed.rl.env``), so the curves of all runs are comparable point by point.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import math
import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from testbed.errors import UserError
from testbed.interrupts import StopSignals, raise_interrupt

#: the paper's sweep (Fig. 7 names 0.05 best at intersection 1 and 0.5 at intersection 2;
#: 2.5 is Fujimoto and Gu's default alpha)
DEFAULT_LAMBDAS = (0.05, 0.1, 0.5, 1.0, 2.5)
SUMMARY_FILE = "sweep_summary.csv"
CURVES_FILE = "sweep_curves.csv"
PLOT_FILE = "sweep.png"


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
    out = Path(spec.out_dir)
    return [SweepRun(float(lam), int(s), out / f"lambda-{lam:g}" / f"seed_{s}") for lam in spec.lambdas
            for s in spec.seeds]


def _dataset_target(dataset: str) -> tuple[str, str]:
    """(intersection, direction) the dataset was built for, from its metadata."""
    from testbed.rl.dataset import load_dataset

    meta = load_dataset(dataset).meta
    return str(meta.get("intersection")), str(meta.get("direction"))


def run_one(spec: SweepSpec, run: SweepRun, intersection: str, direction: str) -> dict[str, Any]:
    """Train (or finish) one run with the closed-loop evaluation; returns its final figures."""
    from testbed.rl.env import evaluate_policy
    from testbed.rl.td3bc import TD3BCConfig
    from testbed.rl.train import train

    def evaluate(act: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
        res = evaluate_policy(act, intersection, direction=direction, episodes=spec.episodes, seed=0,
                              density=spec.density)
        return {k: v for k, v in res.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}

    result = train(spec.dataset, run.folder, lambda_=run.lambda_, form=spec.form, seed=run.seed, steps=spec.steps,
                   eval_every=spec.eval_every, evaluate=evaluate, progress=False, resume=True, threads=1,
                   config=TD3BCConfig(hidden_sizes=spec.hidden_sizes, critic_hidden_sizes=spec.critic_hidden_sizes,
                                      engine=spec.engine))
    return {"lambda": run.lambda_, "seed": run.seed, **{k: v for k, v in result.final.items()
                                                        if isinstance(v, (int, float))}}


def worker_init() -> None:
    """Set up a worker process of a sweep or an experiment matrix: one torch thread, Ctrl-C and
    SIGTERM unwind it (its files and SUMO folder cleaned up), and it dies with its parent."""
    # one thread per run: two runs on two cores beat one run with two threads (small networks)
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # SIGTERM from the sweep (or from Linux when the sweep process dies, even by SIGKILL) unwinds
    # the run like Ctrl-C: the checkpoint of the last evaluation stays, SUMO's run folder is removed
    signal.signal(signal.SIGTERM, raise_interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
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


def run_sweep(spec: SweepSpec, progress: bool = True) -> pd.DataFrame:
    """Train every unfinished run, ``spec.jobs`` at a time; returns the summary (see ``summarize``)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    runs = plan_sweep(spec)
    intersection, direction = _dataset_target(spec.dataset)
    todo = [r for r in runs if not _finished(r, spec.steps)]
    with Progress(TextColumn("[bold]sweep[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), disable=not progress) as bar:
        task = bar.add_task(f"{len(spec.lambdas)} lambdas x {len(spec.seeds)} seeds", total=len(runs),
                            completed=len(runs) - len(todo))
        if todo:
            ctx = mp.get_context("spawn")  # fresh interpreters: no inherited SUMO or torch state
            stop_signals = StopSignals(signal.SIGTERM).install()  # `kill` stops the workers too
            pool = cf.ProcessPoolExecutor(max_workers=min(spec.jobs, len(todo)), mp_context=ctx,
                                          initializer=worker_init)
            try:
                futures = {pool.submit(run_one, spec, r, intersection, direction): r for r in todo}
                for fut in cf.as_completed(futures):
                    fut.result()  # a failed run stops the sweep; finished runs stay on disk
                    bar.advance(task)
            except BaseException:
                # Ctrl-C, SIGTERM or a failed run: stop the workers now; every run keeps its last checkpoint
                for proc in list(getattr(pool, "_processes", {}).values()):
                    proc.terminate()
                pool.shutdown(wait=True, cancel_futures=True)
                raise
            finally:
                stop_signals.restore()
            pool.shutdown(wait=True)
    curves = collect_curves(spec)
    summary = summarize(curves)
    out = Path(spec.out_dir)
    curves.to_csv(out / CURVES_FILE, index=False)
    summary.to_csv(out / SUMMARY_FILE, index=False)
    plot_sweep(summary, out / PLOT_FILE, title=f"TD3+BC lambda sweep: {intersection}, {direction} "
               f"({spec.form} form, {len(spec.seeds)} seeds)")
    return summary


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


def plot_sweep(summary: pd.DataFrame, path: str | Path, title: str = "TD3+BC lambda sweep") -> Path:
    """Mean normalized reward per lambda against training steps, 95 % interval shaded (Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for lam, g in summary.groupby("lambda", sort=True):
        g = g.sort_values("step")
        line, = ax.plot(g["step"], g["mean"], label=f"lambda = {lam:g}")
        ax.fill_between(g["step"], g["ci95_low"], g["ci95_high"], color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("training step")
    ax.set_ylabel("normalized reward (mean per-step reward)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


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
