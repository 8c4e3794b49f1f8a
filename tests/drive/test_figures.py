"""The matrix's box plots, read on the matplotlib objects: labels with units, n per box, the empty box's note,
legend entries that are the artists drawn, and the paper's printed values where (and only where) it prints them."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from testbed.drive.experiment import PAPER  # noqa: E402
from testbed.drive.figures import PANELS, box_figure, load_paper_figures  # noqa: E402
from testbed.errors import UserError  # noqa: E402

PAPER_TEXT = Path(__file__).parents[3] / "shared" / "seed" / "000_933e9d8c5ea08cb3.txt"


def _results(n: int = 4, conventional_completes: bool = True, experiment: str = "hil") -> pd.DataFrame:
    rng = np.random.default_rng(1)
    rows = []
    for route in (1, 2):
        for agent in ("local1", "local2", "conventional"):
            for k in range(n):
                done = conventional_completes or agent != "conventional"
                rows.append({"mode": "fast", "experiment": experiment, "route": route, "density": "low",
                             "agent": agent, "run": k, "normalized_reward": 0.5 + 0.1 * rng.random(),
                             "mean_safety": 0.6 + 0.1 * rng.random(), "travel_time_s": 8 + 2 * rng.random(),
                             "completed": done, "timed_out": not done, "pass_started": True})
    return pd.DataFrame(rows)


@pytest.fixture
def figure():
    made = []

    def make(*args, **kw):
        made.append(box_figure(*args, **kw))
        return made[-1]

    yield make
    for f in made:
        plt.close(f)


def _paper_marks(ax) -> list:
    return [ln for ln in ax.get_lines() if ln.get_gid() == "paper"]


def _notes(ax, gid: str) -> list[str]:
    return [t.get_text() for t in ax.texts if t.get_gid() == gid]


def test_every_panel_has_labels_with_units_and_n_per_box(figure):
    fig = figure(_results(), 1)
    axes = fig.axes
    assert len(axes) == len(PANELS)
    for ax, (_, title, _) in zip(axes, PANELS):
        assert ax.get_title().startswith(title) and "Fig. 8" in ax.get_title()
        assert re.search(r"\(.+\)$", ax.get_ylabel()), ax.get_ylabel()  # its unit
        assert ax.get_xlabel()
        ticks = [t.get_text() for t in ax.get_xticklabels()]
        assert ticks == ["local1\nn=4", "local2\nn=4", "conventional\nn=4"]
    assert fig.axes[2].get_ylabel() == "travel time (s)"
    assert "route #1" in fig._suptitle.get_text()


def test_a_networked_pass_the_agent_did_not_drive_has_no_place_in_its_box(figure):
    """A local agent whose download failed left the planner to drive (0 local steps): not the agent's box."""
    df = _results()
    df["mode"], df["local_steps"] = "networked", np.where(df["agent"] == "conventional", 0, 50)
    df.loc[(df["agent"] == "local1") & (df["run"] < 3), "local_steps"] = 0
    ticks = [t.get_text() for t in figure(df, 1).axes[0].get_xticklabels()]
    assert ticks == ["local1\nn=1", "local2\nn=4", "conventional\nn=4"]


def test_legend_entries_are_the_artists_drawn(figure):
    for route in (1, 2):
        fig = figure(_results(), route)
        for ax in fig.axes:
            legend = ax.get_legend()
            assert legend is not None
            labels = [t.get_text() for t in legend.get_texts()]
            # the labelled artists of the axes are the legend's entries, one for one, drawn alike
            drawn = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
            assert sorted(labels) == sorted(drawn)
            for text, h in zip(labels, legend.legend_handles):
                a = drawn[text]
                assert (h.get_marker(), h.get_color(), h.get_linewidth()) == \
                    (a.get_marker(), a.get_color(), a.get_linewidth()), text
            assert {"median", "mean (bold)"} <= set(labels)
            assert labels.count("median") == 1  # one entry per kind, not one per box


def test_every_legend_lies_inside_the_figure(figure):
    """Panel (c)'s legend ran past the figure's right edge and was cut ("... on the conventional mean,")."""
    for experiment in ("hil", "poc"):
        for route in (1, 2):
            fig = figure(_results(experiment=experiment), route)
            renderer = fig.canvas.get_renderer()
            width = fig.bbox.x1
            for ax in fig.axes:
                box = ax.get_legend().get_window_extent(renderer)
                assert 0 <= box.x0 and box.x1 <= width, (experiment, route, ax.get_title(), box.x1, width)


def test_the_papers_printed_changes_are_drawn_on_our_conventional_mean(figure):
    df = _results()
    fig = figure(df, 1)
    conv = df[(df["route"] == 1) & (df["agent"] == "conventional")]
    safety, combined, travel = fig.axes[1], fig.axes[0], fig.axes[2]
    (mark,) = _paper_marks(safety)
    assert mark.get_xdata()[0] == 1  # local1's box
    assert mark.get_ydata()[0] == pytest.approx(conv["mean_safety"].mean() * 1.058)
    assert "Fig. 8(b)" in mark.get_label() and "+5.8 %" in mark.get_label()
    (mark,) = _paper_marks(travel)
    assert mark.get_ydata()[0] == pytest.approx(conv["travel_time_s"].mean() * (1 - 0.089))
    # the combined reward: the paper prints no value; nothing is drawn and the panel says so
    assert _paper_marks(combined) == []
    assert any("Fig. 8(a)" in n and "no value printed" in n for n in _notes(combined, "paper-note"))
    # route 2 is the paper's Fig. 9: local2's +4.1 % and -9.1 %, at local2's box
    fig = figure(df, 2)
    (mark,) = _paper_marks(fig.axes[1])
    assert mark.get_xdata()[0] == 2 and "Fig. 9(b)" in mark.get_label() and "+4.1 %" in mark.get_label()
    # the field trial's values on a PoC matrix
    fig = figure(_results(experiment="poc"), 1)
    labels = [m.get_label() for ax in fig.axes for m in _paper_marks(ax)]
    assert len(labels) == 2 and "+9.3 %" in labels[0] and "-14.6 %" in labels[1]
    assert _paper_marks(figure(_results(experiment="poc"), 2).axes[1]) == []  # the PoC ran route 1 only


def test_an_empty_box_says_0_completed_and_draws_no_paper_value(figure):
    fig = figure(_results(conventional_completes=False), 1)
    travel = fig.axes[2]
    assert [t.get_text() for t in travel.get_xticklabels()][2] == "conventional\nn=0"
    (note,) = _notes(travel, "empty-note")
    assert note.startswith("0 completed") and "of 4" in note and "4 timed out" in note
    assert _paper_marks(travel) == []  # no conventional mean to put the paper's change on
    assert any("not drawn" in n for n in _notes(travel, "paper-note"))
    assert _notes(fig.axes[0], "empty-note") == []  # the rewards of those passes are there


def test_the_papers_values_come_from_the_data_file_with_their_figure():
    figs = load_paper_figures()
    assert PAPER == {("hil", "local1", 1): (5.8, -8.9), ("hil", "local2", 2): (4.1, -9.1),
                     ("poc", "local1", 1): (9.3, -14.6)}
    assert all(re.fullmatch(r"Figs?\. \d.*", c.figure) for c in figs.changes)
    for c in figs.changes:  # the sentence holds the number it is quoted for
        assert f"{abs(c.change_pct):g}%" in c.text, c
    if PAPER_TEXT.is_file():  # the quotes are the paper's words (its LaTeX, escapes removed)
        paper = " ".join(PAPER_TEXT.read_text(encoding="utf-8").replace("\\", "").split())
        for c in figs.changes:
            for part in c.text.split(" ... "):
                assert part in paper, part


def test_a_malformed_paper_file_is_refused_naming_its_key(tmp_path):
    good = load_paper_figures().source
    text = Path(good).read_text(encoding="utf-8")
    bad = tmp_path / "p.yaml"
    bad.write_text(text.replace("    change_pct: 5.8\n", "    change_pct: 5.8\n    chnage: 1\n", 1), encoding="utf-8")
    with pytest.raises(UserError, match=r"p\.yaml: changes\[0\]\.chnage: unknown key"):
        load_paper_figures(bad)
    bad.write_text(text.replace("measure: mean_safety", "measure: safety", 1), encoding="utf-8")
    with pytest.raises(UserError, match=r"changes\[0\]\.measure: 'safety'"):
        load_paper_figures(bad)
