"""The sweep's figure and progress: the band named as a 95 % interval over seeds, "converged" in a title only by the
converged rule, and a progress count of gradient steps over every run (read from the runs' learning curves)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from testbed.rl.sweep import (  # noqa: E402
    CONVERGED_MIN_POINTS,
    StepCounter,
    SweepRun,
    SweepSpec,
    convergence,
    steps_done,
    summarize,
    sweep_figure,
)


def _curves(points: int, seeds: int = 3, slope: float = 0.0, every: int = 400) -> pd.DataFrame:
    """Learning curves of two lambdas: a level per seed (spread 0.1) plus ``slope`` per evaluation point."""
    return pd.DataFrame([{"lambda_sweep": lam, "seed": s, "step": every * i,
                          "normalized_reward": 0.5 + 0.05 * s + slope * i + (0.1 if lam == 0.5 else 0.0)}
                         for lam in (0.05, 0.5) for s in range(seeds) for i in range(points + 1)])


def test_converged_only_by_the_rule():
    # ldt agents train --steps 800 --eval-every 400: two points after step 0
    short = convergence(summarize(_curves(2)))
    assert not short.converged and f"2 evaluation points after step 0 (the rule needs {CONVERGED_MIN_POINTS})" \
        in short.why
    assert short.title().startswith("not converged")
    flat = convergence(summarize(_curves(CONVERGED_MIN_POINTS)))
    assert flat.converged and flat.title().startswith("converged")
    # still climbing: the last window's mean is 5 points (0.05 each) above the one before: 0.25 > the
    # interval's half width, t(0.975, 2) * 0.05 / sqrt(3) = 0.124
    climbing = convergence(summarize(_curves(CONVERGED_MIN_POINTS, slope=0.05)))
    assert not climbing.converged and "still moves" in climbing.why
    one_seed = convergence(summarize(_curves(CONVERGED_MIN_POINTS, seeds=1)))
    assert not one_seed.converged and "one seed" in one_seed.why


@pytest.mark.parametrize("points", [2, CONVERGED_MIN_POINTS])
def test_the_figure_names_its_band_and_says_converged_only_by_the_rule(points):
    summary = summarize(_curves(points))
    fig = sweep_figure(summary, "TD3+BC lambda sweep: intersection-1, right (raw form, 3 seeds)")
    try:
        (ax,) = fig.axes
        title = ax.get_title()
        assert ("\nconverged" in title) == (points >= CONVERGED_MIN_POINTS)
        assert ("not converged" in title) == (points < CONVERGED_MIN_POINTS)
        assert ax.get_xlabel() == "training step" and "normalized reward" in ax.get_ylabel()
        legend = ax.get_legend()
        labels = [t.get_text() for t in legend.get_texts()]
        # the legend's entries are the labelled artists: two mean curves and one band entry
        drawn = [a for a in [*ax.get_lines(), *ax.collections] if not a.get_label().startswith("_")]
        assert sorted(labels) == sorted(a.get_label() for a in drawn)
        bands = [c for c in ax.collections if not c.get_label().startswith("_")]
        assert len(bands) == 1 and bands[0].get_label() == "95 % t-interval of the mean over seeds (3 seeds)"
        assert len(ax.collections) == 2  # one band per lambda, one legend entry for them
        assert {"lambda = 0.05 (mean of 3 seeds)", "lambda = 0.5 (mean of 3 seeds)"} <= set(labels)
        # the band is that interval
        g = summary[summary["lambda"] == 0.05].sort_values("step")
        ys = np.concatenate([p.vertices[:, 1] for p in ax.collections[0].get_paths()])
        assert ys.min() == pytest.approx(g["ci95_low"].min()) and ys.max() == pytest.approx(g["ci95_high"].max())
    finally:
        plt.close(fig)


def _curve_file(folder, steps: list[int], cut: str = "") -> None:
    folder.mkdir(parents=True)
    rows = "".join(f"{s},1.0,raw,0.05\n" for s in steps)
    (folder / "learning_curve.csv").write_text("step,wall_s,form,lambda\n" + rows + cut)


def test_progress_counts_steps_over_every_run(tmp_path):
    """Three seeds of 800 steps: one finished, one at its first point (400), one not started; a row cut
    mid-write does not count. The bar reads 1200 of 2400 steps, not "0/3" runs."""
    spec = SweepSpec(dataset="d", out_dir=str(tmp_path), lambdas=(0.05,), seeds=(0, 1, 2), steps=800)
    runs = [SweepRun(0.05, s, tmp_path / f"seed_{s}") for s in range(3)]
    _curve_file(runs[0].folder, [0, 400, 800])
    _curve_file(runs[1].folder, [0, 400], cut="80")
    assert steps_done(runs[1].folder, 800) == 400 and steps_done(runs[2].folder, 800) == 0
    counter = StepCounter([(spec, r) for r in runs])
    assert counter.total == 2400 and counter.done() == 1200 and counter.runs_text() == "1/3"
    # a resumed run rewrites the rows after its checkpoint: the count does not go back
    (runs[1].folder / "learning_curve.csv").write_text("step,wall_s,form,lambda\n0,1.0,raw,0.05\n")
    assert counter.done() == 1200


def test_the_papers_fig7_value_is_drawn_where_it_prints_one():
    """Fig. 7(a): lambda 0.05 at RSU #1 converges around 0.59 (raw form): a dotted line with its legend entry.
    Fig. 7(b) prints no value: a note, no line. The normalized form is not the paper's: a note, no line."""
    summary = summarize(_curves(2))
    for inter, form, drawn in (("intersection-1", "raw", True), ("intersection-2", "raw", False),
                               ("intersection-1", "normalized", False)):
        fig = sweep_figure(summary, "t", intersection=inter, form=form)
        try:
            (ax,) = fig.axes
            marks = [ln for ln in ax.get_lines() if ln.get_gid() == "paper"]
            notes = [t.get_text() for t in ax.texts if t.get_gid() == "paper-note"]
            labels = [t.get_text() for t in ax.get_legend().get_texts()]
            if drawn:
                (mark,) = marks
                assert list(mark.get_ydata()) == [0.59, 0.59] and notes == []
                assert mark.get_label() in labels and "Fig. 7(a)" in mark.get_label()
            else:
                assert marks == [] and len(notes) == 1 and "Fig. 7" in notes[0]
                assert not [la for la in labels if la.startswith("paper")]
        finally:
            plt.close(fig)


def test_the_fig7_values_are_the_papers_words(tmp_path):
    from pathlib import Path

    from testbed.errors import UserError
    from testbed.rl.sweep import PAPER_FIG7_FILE, paper_fig7

    paper = Path(__file__).parents[3] / "shared" / "seed" / "000_933e9d8c5ea08cb3.txt"
    for c in paper_fig7().converged:
        assert f"{c['normalized_reward']:g}" in c["text"] and f"{c['lambda']:g}" in c["text"]
        if paper.is_file():
            assert c["text"] in " ".join(paper.read_text(encoding="utf-8").replace("\\", "").split())
    bad = tmp_path / "p.yaml"
    bad.write_text(PAPER_FIG7_FILE.read_text().replace("    form: raw\n", "    from: raw\n"))
    with pytest.raises(UserError, match=r"p\.yaml: converged\[0\]\.f"):
        paper_fig7(bad)


def test_a_lambda_has_one_colour_in_every_panel():
    """Fig. 7's raw and normalized panels hold different grids (here 0.05, 0.5 and 0.5, 2.5): the same
    lambda must be drawn in the same colour in both, and different lambdas in different ones."""
    def colours(lambdas):
        curves = pd.DataFrame([{"lambda_sweep": lam, "seed": s, "step": 400 * i, "normalized_reward": 0.5}
                               for lam in lambdas for s in range(2) for i in range(3)])
        fig = sweep_figure(summarize(curves))
        got = {line.get_label().split(" ")[2]: line.get_color() for line in fig.axes[0].get_lines()
               if line.get_label().startswith("lambda = ")}
        plt.close(fig)
        return got

    left, right = colours((0.05, 0.5)), colours((0.5, 2.5))
    assert left["0.5"] == right["0.5"]
    assert len({left["0.05"], left["0.5"], right["2.5"]}) == 3
    wide = colours((0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2.5, 5, 10))
    assert len(set(map(str, wide.values()))) == 12
