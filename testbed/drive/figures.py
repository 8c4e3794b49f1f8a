"""The experiment matrix's box plots (the paper's Figs. 8 and 9), with the paper's printed values beside ours.

Who does what: ``load_paper_figures`` reads what the paper prints for those figures
(``paper_figures.yaml`` beside this module, validated on load: each value with its figure and the
sentence that prints it); ``box_figure`` draws one route's three panels and returns the matplotlib
Figure, so tests can read its labels, legends and notes; ``plot_matrix`` saves one per route.

What a reader gets in every panel: the y axis with its unit, the number of passes in each box (n,
in the tick label), a note where a box is empty ("0 completed" for the travel time, "no pass" for a
reward), the mean as a bold line (the paper's figures draw theirs so) next to the median, and, where
the paper prints a value for that panel, a star at that value with a legend entry naming its figure.
The paper prints only changes of a local agent's mean against the conventional agent's, so its star
stands at *our* conventional mean times (1 + the paper's change): where our local box's mean lies
against that star reads as ours against the paper's change. A panel whose value the paper does not
print says so in a note instead of drawing anything.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.drive.protocol import AGENTS, MODES, ROUTES, agent_drove
from testbed.errors import UserError

__all__ = ["PaperChange", "NotPrinted", "PaperFigures", "load_paper_figures", "paper_table", "box_figure",
           "plot_matrix", "PANELS", "PAPER_FIGURES_FILE"]

PAPER_FIGURES_FILE = Path(__file__).with_name("paper_figures.yaml")

#: the panels of a route's figure: (column, title, y-axis label with its unit), the paper's (a), (b), (c)
PANELS = (("normalized_reward", "(a) combined reward", "normalized combined reward (0-1)"),
          ("mean_safety", "(b) safety reward", "normalized safety reward (0-1)"),
          ("travel_time_s", "(c) travel time in the 15 m local range", "travel time (s)"))
#: the paper's figure of each route: route -> figure number
ROUTE_FIGURE = {1: 8, 2: 9}
PAPER_MARKER = {"marker": "*", "markersize": 13, "color": "tab:orange", "markeredgecolor": "black",
                "linestyle": "none", "zorder": 5}


@dataclass(frozen=True)
class PaperChange:
    """A change of a local agent's mean against the conventional agent's, as the paper prints it."""

    figure: str
    experiment: str
    """"hil" (the HiL simulation) or "poc" (the field trial)"""
    route: int
    agent: str
    measure: str
    """the results column the change is of (``mean_safety``, ``travel_time_s``)"""
    change_pct: float
    text: str
    """the paper's sentence that prints the value"""


@dataclass(frozen=True)
class NotPrinted:
    """A panel (or all of them: route and measure None) whose value the paper does not print."""

    figure: str
    route: int | None
    measure: str | None
    why: str


@dataclass(frozen=True)
class PaperFigures:
    changes: tuple[PaperChange, ...]
    not_printed: tuple[NotPrinted, ...]
    source: str

    def change(self, experiment: str, route: int, agent: str, measure: str) -> PaperChange | None:
        return next((c for c in self.changes if (c.experiment, c.route, c.agent, c.measure)
                     == (experiment, int(route), agent, measure)), None)

    def missing(self, route: int, measure: str) -> list[NotPrinted]:
        return [n for n in self.not_printed if n.route == int(route) and n.measure == measure]


_MEASURES = {c for c, _, _ in PANELS}


def _entry(item: Any, cls: type, where: str, types: dict[str, tuple[type, ...]]) -> Any:
    if not isinstance(item, dict):
        raise UserError(f"{where}: expected a mapping, got {type(item).__name__}")
    unknown = sorted(set(item) - set(types))
    if unknown:
        raise UserError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(types)})")
    missing = [k for k in types if k not in item]
    if missing:
        raise UserError(f"{where}.{missing[0]}: missing")
    for k, allowed in types.items():
        v = item[k]
        if isinstance(v, bool) or not isinstance(v, allowed):
            raise UserError(f"{where}.{k}: {v!r} is not {' or '.join(t.__name__ for t in allowed)}")
    return cls(**{k: (float(v) if k == "change_pct" else v) for k, v in item.items()})


def load_paper_figures(path: str | Path = PAPER_FIGURES_FILE) -> PaperFigures:
    """The paper's printed values for Figs. 8 and 9 from ``path``; a malformed file is refused naming its key."""
    from testbed.config import read_yaml

    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict) or set(data) != {"changes", "not_printed"}:
        raise UserError(f"{path}: expected the keys changes and not_printed, got "
                        f"{sorted(data) if isinstance(data, dict) else type(data).__name__}")
    changes = []
    for i, item in enumerate(data["changes"] or []):
        c = _entry(item, PaperChange, f"{path}: changes[{i}]",
                   {"figure": (str,), "experiment": (str,), "route": (int,), "agent": (str,), "measure": (str,),
                    "change_pct": (int, float), "text": (str,)})
        if c.experiment not in ("hil", "poc"):
            raise UserError(f"{path}: changes[{i}].experiment: {c.experiment!r} (allowed: hil, poc)")
        if c.measure not in _MEASURES:
            raise UserError(f"{path}: changes[{i}].measure: {c.measure!r} (allowed: {', '.join(sorted(_MEASURES))})")
        changes.append(c)
    keys = [(c.experiment, c.route, c.agent, c.measure) for c in changes]
    if len(set(keys)) != len(keys):
        raise UserError(f"{path}: changes: a value is given twice for one experiment, route, agent and measure")
    missing = [_entry(item, NotPrinted, f"{path}: not_printed[{i}]",
                      {"figure": (str,), "route": (int, type(None)), "measure": (str, type(None)), "why": (str,)})
               for i, item in enumerate(data["not_printed"] or [])]
    return PaperFigures(tuple(changes), tuple(missing), str(path))


def paper_table(figures: PaperFigures | None = None) -> dict[tuple[str, str, int], tuple[float | None, float | None]]:
    """(experiment, agent, route) -> (safety change %, travel time change %) as the summary puts them beside ours."""
    figures = figures or load_paper_figures()
    out: dict[tuple[str, str, int], tuple[float | None, float | None]] = {}
    for c in figures.changes:
        key = (c.experiment, c.agent, c.route)
        safety, tt = out.get(key, (None, None))
        out[key] = (c.change_pct, tt) if c.measure == "mean_safety" else (safety, c.change_pct)
    return out


def _box_rows(d: pd.DataFrame, agent: str, column: str) -> pd.Series:
    """One box's values: the agent's passes (a test without a pass has none; nor one the agent did not drive,
    ``protocol.agent_drove``), travel time of completed ones only."""
    rows = d[d["agent"] == agent]
    if "pass_started" in rows:
        rows = rows[rows["pass_started"].fillna(False).astype(bool)]
    if len(rows):
        rows = rows[rows.apply(agent_drove, axis=1).astype(bool)]
    if column == "travel_time_s":
        rows = rows[rows["completed"].fillna(False).astype(bool)]
    return pd.to_numeric(rows[column], errors="coerce").dropna()


def _empty_note(d: pd.DataFrame, agent: str, column: str) -> str:
    """Why a box is empty: "0 completed" (with what ended the passes), or "no pass"."""
    rows = d[d["agent"] == agent]
    tests = len(rows)
    if "pass_started" in rows:
        rows = rows[rows["pass_started"].fillna(False).astype(bool)]
    if not len(rows):
        return f"no pass\n(0 of {tests} tests)"
    if column != "travel_time_s":
        return f"no value\n({len(rows)} passes)"
    timed = int(rows["timed_out"].fillna(False).astype(bool).sum()) if "timed_out" in rows else 0
    return f"0 completed\nof {len(rows)}" + (f"\n({timed} timed out)" if timed else "")


def box_figure(df: pd.DataFrame, route: int, experiment: str | None = None, agents: Sequence[str] | None = None,
               figures: PaperFigures | None = None):
    """One route's figure: the three panels of the paper's Fig. 8 (route 1) or 9 (route 2) as a matplotlib Figure.

    ``df``: the matrix's results (``experiment.load_results``); ``experiment`` ("hil" or "poc": whose
    printed values are drawn; default the rows' own); ``agents`` in their box order (default: the
    paper's, as present)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    figures = figures or load_paper_figures()
    d = df[df["route"] == route]
    if experiment is None:
        experiment = str(d["experiment"].iloc[0]) if "experiment" in d and len(d) else "hil"
    agents = list(agents) if agents is not None else [a for a in AGENTS if a in set(d["agent"])] + sorted(
        set(d["agent"]) - set(AGENTS))
    fig_no = ROUTE_FIGURE.get(int(route))
    fig, axes = plt.subplots(1, len(PANELS), figsize=(13, 5.6))
    # legends and notes go below each panel, where they hide no box
    fig.subplots_adjust(left=0.06, right=0.99, top=0.86, bottom=0.36, wspace=0.28)
    positions = np.arange(1, len(agents) + 1)
    for ax, (col, title, ylabel) in zip(axes, PANELS):
        boxes = [_box_rows(d, a, col) if col in d else pd.Series(dtype=float) for a in agents]
        filled = [i for i, b in enumerate(boxes) if len(b)]
        handles: list[Any] = []
        if filled:
            bp = ax.boxplot([boxes[i].to_numpy() for i in filled], positions=positions[filled], widths=0.5,
                            showmeans=True, meanline=True, manage_ticks=False,
                            medianprops={"color": "tab:blue", "linewidth": 1.2},
                            meanprops={"color": "black", "linewidth": 2.2, "linestyle": "-"})
            bp["medians"][0].set_label("median")
            bp["means"][0].set_label("mean (bold)")
            handles += [bp["medians"][0], bp["means"][0]]
        ax.set_xticks(positions, [f"{a}\nn={len(b)}" for a, b in zip(agents, boxes)])
        ax.set_xlim(0.4, len(agents) + 0.6)
        ax.set_xlabel("agent (n: passes in the box)" if col != "travel_time_s" else
                      "agent (n: completed passes in the box)")
        ax.set_ylabel(ylabel)
        ax.set_title(title + (f" (paper: Fig. {fig_no})" if fig_no else ""), fontsize=9)
        ax.grid(alpha=0.3)
        lo, hi = ax.get_ylim()
        for i, b in enumerate(boxes):
            if not len(b):
                ax.text(positions[i], (lo + hi) / 2, _empty_note(d, agents[i], col), ha="center", va="center",
                        fontsize=8, color="#a00", gid="empty-note")
        notes = []
        conv = boxes[agents.index("conventional")] if "conventional" in agents else pd.Series(dtype=float)
        for i, a in enumerate(agents):
            c = figures.change(experiment, int(route), a, col)
            if c is None:
                continue
            what = f"paper {c.figure} ({experiment.upper()}): {a} {c.change_pct:+.1f} % on the conventional mean"
            if not len(conv):
                notes.append(f"{what}: not drawn (the conventional agent has no value here)")
                continue
            y = float(conv.mean()) * (1 + c.change_pct / 100)
            # two lines: one would run past the figure's right edge under panel (c)
            line, = ax.plot([positions[i]], [y], label=what.replace(" on the ", "\non the ") + ", on ours",
                            gid="paper", **PAPER_MARKER)
            handles.append(line)
        if not any(figures.change(experiment, int(route), a, col) for a in agents):
            notes += [f"paper {n.figure}: {n.why}" for n in figures.missing(int(route), col)]
            if not figures.missing(int(route), col):
                notes.append(f"paper: no value printed for this panel ({experiment.upper()}, route #{route})")
        if handles:
            ax.legend(handles=handles, labels=[h.get_label() for h in handles], fontsize=7, loc="upper left",
                      bbox_to_anchor=(0.0, -0.2), frameon=False)
        if notes:
            lines = sum(h.get_label().count("\n") + 1 for h in handles)
            ax.text(0.0, -0.2 - 0.075 * (lines + 0.6), "\n".join(_wrap(n, 62) for n in notes),
                    transform=ax.transAxes, fontsize=7, va="top", ha="left", color="#555", gid="paper-note")
    mode = str(d["mode"].iloc[0]) if "mode" in d and len(d) else "fast"
    general = next((n.why for n in figures.not_printed if n.route is None), "")
    intersection = ROUTES.get(int(route), (route,))[0]
    fig.suptitle(f"route #{route} (intersection {intersection}), {len(d)} tests, {MODES.get(mode, mode)}\n"
                 f"stars: the paper's printed change applied to our conventional mean"
                 + (f"; {general}" if general else ""), fontsize=8)
    return fig


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def plot_matrix(df: pd.DataFrame, out_dir: str | Path) -> list[Path]:
    """``OUT/fig-route-<n>.png`` for every route of the results (``box_figure``)."""
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    if not len(df):
        return paths
    figures = load_paper_figures()
    for route in sorted(df["route"].unique()):
        fig = box_figure(df, int(route), figures=figures)
        p = Path(out_dir) / f"fig-route-{int(route)}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
