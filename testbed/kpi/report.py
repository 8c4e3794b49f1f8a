"""``ldt report RUN_DIR``: a self-contained HTML report of a run, and CSV files of every table.

``index.html`` needs nothing but itself: the plots are PNGs embedded as data
URIs, the style is inline, there is no script from elsewhere. It opens with the
overall verdict of the KPI check (PASS, FAIL, VOID, AT RISK or INCOMPLETE with
the counts of the same verdict rows ``ldt kpi check`` prints), then the verdict
table (every measured value with its unit, the emulator's error beside every
row whose samples crossed an emulated link), the emulator's own timing error
per link (the run's ``link_timing``), the CP latency CDF and its time series against
the CAV's distance to the RSU, PDR and data rate per second, the download
timeline (bytes per link over time, retries, the moment the agent was loaded
against the moment the CAV entered the local driving range), the driving
results (box plots of an experiment folder, ``--experiment``), and the
inference timing histogram.

Every time axis counts from one origin, the run's start (``run.json``'s
``go_ns``, the moment the orchestrator let the drive begin), so a moment reads
the same in every plot. The PDR plot bins messages by the second they were
sent: a second in Wi-Fi range with no receipt is a 0 % point (an outage shows),
a message sent out of range does not count (the rule of the PDR verdict, so the
bins add up to it), and seconds out of range are shaded and left out.

Each plot's ``<img>`` carries its axes in ``data-plot`` (JSON: the time
origin, each axes' x limits, and the x of every marker line it drew, read back
from matplotlib's artists), and a small inline script records in ``data-``
attributes of ``<body>`` whether every image loaded, any script error, and the
layout (page, table, reason and emulator error column widths): the tests read
them from headless Chromium's DOM.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.errors import UserError
from testbed.kpi.check import AT_RISK, FAIL, NOT_APPLICABLE, PASS, VOID, exit_code
from testbed.runs import schema as S

__all__ = ["write_report", "Overall", "overall", "run_origin", "cp_pdr_per_second"]

#: verdicts of ``testbed.kpi.check`` that leave a run's overall verdict at PASS; a fail makes it FAIL; a void row
#: VOID and an at-risk row AT RISK (the emulator's own error decided them); any other ("not measured", "not
#: shown", or a word this module does not know) makes it INCOMPLETE: never a pass
_PASSING = (PASS, NOT_APPLICABLE)
_FAILING = (FAIL,)
_EMULATOR = (VOID, AT_RISK)

_STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;padding:0 1em;
color:#222}
h1{font-size:1.5em}h2{font-size:1.15em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.75em;width:100%;table-layout:auto}
td,th{border:1px solid #ccc;padding:3px 5px;text-align:right;vertical-align:top}
th{background:#f4f4f4}td.l,th.l{text-align:left}th.c{text-align:center}td.w{overflow-wrap:break-word}td.id{white-space:nowrap}
.set{color:#555;font-size:.9em}
th.reason,td.reason{text-align:left}pre{white-space:pre-wrap;overflow-wrap:anywhere}
#verdicts{table-layout:fixed}#verdicts td{overflow-wrap:anywhere}#verdicts td.v{overflow-wrap:normal}
@media (max-width:900px){table{font-size:.68em}td,th{padding:2px 3px}}
.pass{background:#e6f4e6}.fail{background:#fbe3e3}.nm{background:#f0f0f0}.na{background:#f7f7fb;color:#666}
img{max-width:100%;box-sizing:border-box;border:1px solid #eee}.note{color:#666;font-size:.85em}
#overall{font-size:1.25em;padding:.6em 1em;border-radius:4px;margin:1em 0;border:2px solid}
#overall b{font-size:1.3em;margin-right:.6em}
#overall.PASS{background:#e6f4e6;border-color:#2e7d32}#overall.FAIL{background:#fbe3e3;border-color:#c62828}
#overall.INCOMPLETE{background:#fff4d6;border-color:#b26a00}
#overall.AT-RISK,#overall.VOID{background:#fff0e0;border-color:#e65100}
.risk{background:#fff0e0}.void{background:#f3e5f5}
"""

_CHECK = """
window.__errors=[];window.addEventListener('error',function(e){window.__errors.push(String(e.message||e))});
var _ce=console.error;console.error=function(){window.__errors.push(Array.prototype.join.call(arguments,' '));
_ce.apply(console,arguments)};
window.addEventListener('load',function(){var imgs=document.images,ok=0,b=document.body,d=document.documentElement;
for(var i=0;i<imgs.length;i++){if(imgs[i].complete&&imgs[i].naturalWidth>0)ok++}
b.setAttribute('data-images',imgs.length);b.setAttribute('data-images-loaded',ok);
var tw=0,tr=0,ts=document.getElementsByTagName('table');
for(var j=0;j<ts.length;j++){var r=ts[j].getBoundingClientRect();tw=Math.max(tw,r.width);tr=Math.max(tr,r.right)}
var cs=getComputedStyle(b);
b.setAttribute('data-page-width',d.clientWidth);b.setAttribute('data-scroll-width',d.scrollWidth);
b.setAttribute('data-body-right',b.getBoundingClientRect().right-parseFloat(cs.paddingRight));
b.setAttribute('data-table-width',tw);b.setAttribute('data-table-right',tr);
var rs=document.querySelector('#verdicts th.reason');
b.setAttribute('data-reason-width',rs?rs.getBoundingClientRect().width:0);
var eh=document.getElementById('emulator-error-head'),er=eh?eh.getBoundingClientRect():null;
b.setAttribute('data-emulator-width',er?er.width:0);b.setAttribute('data-emulator-right',er?er.right:0);
var wr=0,wd='',all=document.querySelectorAll('body *');
for(var k=0;k<all.length;k++){var q=all[k].getBoundingClientRect();if(q.width>0&&q.right>wr){wr=q.right;
wd=all[k].tagName.toLowerCase()+(all[k].id?'#'+all[k].id:'')+(all[k].className?'.'+all[k].className:'')}}
b.setAttribute('data-widest-right',wr);b.setAttribute('data-widest',wd);
b.setAttribute('data-errors',window.__errors.length);
b.setAttribute('data-error-text',window.__errors.join(' | '))});
"""


# --- the overall verdict -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Overall:
    """The run's verdict in one word, with the counts of the verdict rows it rests on."""

    verdict: str
    """PASS (every row passes or does not apply, the run completed), FAIL (a row fails in a completed
    run), INCOMPLETE (the run did not complete, or a row was not measured or not shown), VOID (else: a row
    the emulator's error voided), AT RISK (else: a row closer to its limit than the emulator's error)."""
    counts: dict[str, int] = field(default_factory=dict)
    """verdict word of ``testbed.kpi.check`` -> rows with it"""
    why: str = ""
    exit_code: int | None = None
    """What ``ldt kpi check RUN`` exits with (2: it refuses an incomplete run without --allow-incomplete)."""


def overall(verdicts: Iterable[str], missing: Sequence[str] = ()) -> Overall:
    """The overall verdict of a run's verdict rows (their ``verdict`` words) and what the run folder lacks
    (``testbed.runs.reader.Completeness.missing``: an interrupted run, a missing table).

    An incomplete run is INCOMPLETE whatever its rows say: what it did not measure could have failed. A row
    that was not measured (or carries a verdict word not known here) is never a pass either.
    """
    words = list(verdicts)
    counts: dict[str, int] = {}
    for w in words:
        counts[w] = counts.get(w, 0) + 1
    n_fail = sum(counts.get(w, 0) for w in _FAILING)
    open_rows = {w: n for w, n in counts.items() if w not in _PASSING and w not in _FAILING}
    if missing:
        return Overall("INCOMPLETE", counts, "incomplete run: " + "; ".join(missing))
    if not words:
        return Overall("INCOMPLETE", counts, "no requirement row was judged")
    if n_fail:
        return Overall("FAIL", counts, f"{n_fail} of {len(words)} requirement rows fail")
    open_rows = {w: n for w, n in open_rows.items() if w not in _EMULATOR}
    if open_rows:
        return Overall("INCOMPLETE", counts, ", ".join(f"{n} {w}" for w, n in open_rows.items())
                       + f" of {len(words)} requirement rows")
    for word in _EMULATOR:  # void outranks at risk: its error is as large as the threshold
        if counts.get(word):
            return Overall(word.upper(), counts, f"{counts[word]} of {len(words)} requirement rows {word}: the "
                           "emulator's own timing error or packet faults could have decided them")
    return Overall("PASS", counts, f"all {len(words)} requirement rows pass or do not apply")


def _banner(o: Overall) -> str:
    order = [PASS, FAIL, AT_RISK, VOID, "not shown", "not measured", NOT_APPLICABLE]
    words = [w for w in order if w in o.counts] + [w for w in o.counts if w not in order]
    counts = ", ".join(f"{o.counts[w]} {w}" for w in words) or "no rows"
    attrs = " ".join(f"data-{w.replace(' ', '-')}='{o.counts[w]}'" for w in words)
    code = "" if o.exit_code is None else f"; <code>ldt kpi check</code> exits {o.exit_code}"
    return (f"<div id='overall' class='{o.verdict.replace(' ', '-')}' data-verdict='{o.verdict}' "
            f"data-exit-code='{o.exit_code}' {attrs}><b>{o.verdict}</b>{html.escape(o.why)} <span class='note'>("
            f"{html.escape(counts)}: the rows of <code>ldt kpi check</code>, below{code})</span></div>")


# --- time origin and ranges ----------------------------------------------------------------------------------------

def run_origin(meta: dict, tables: dict[str, pd.DataFrame]) -> tuple[int | None, str]:
    """(ns, what it is): the one time origin of every plot.

    ``run.json``'s ``go_ns`` (the orchestrator's go, the drive's t = 0); a run folder without it counts from
    its first world step, else from its first CP message sent.
    """
    if meta.get("go_ns"):
        return int(meta["go_ns"]), "the run's start"
    ticks = tables.get(S.WORLD_TICKS, pd.DataFrame())
    if len(ticks) and {S.WALL_NS, S.RUN_T} <= set(ticks):
        return int((ticks[S.WALL_NS] - ticks[S.RUN_T] * 1e9).min()), "the first world step"
    tx = tables.get(S.CP_TX, pd.DataFrame())
    if len(tx):
        return int(tx[S.SEND_NS].min()), "the first CP message sent"
    return None, ""


def _end_ns(tables: dict[str, pd.DataFrame]) -> int:
    ends = [int(tables[n][c].max()) for n, c in ((S.CP_TX, S.SEND_NS), (S.CP_RX, S.RECV_NS), (S.CAV_STATE, S.WALL_NS))
            if len(tables.get(n, ())) and c in tables[n]]
    return max(ends) + 1 if ends else 0


def cp_pdr_per_second(tx: pd.DataFrame, rx: pd.DataFrame, intervals: list[tuple[int, int]],
                      origin_ns: int, end_ns: int | None = None) -> pd.DataFrame:
    """PDR per 1 s bin of send time since ``origin_ns``, over the messages sent inside ``intervals``.

    Columns: ``t_s`` (the bin's start, s), ``sent`` (distinct sequence numbers sent in range in the bin),
    ``received`` (of those, received), ``pdr_pct`` (NaN where nothing was sent in range: such a bin is out of
    range, not a 0), ``partial`` (the bin runs past ``end_ns``, the run's last record: its last messages had
    no time to arrive before the receivers stopped, so a lower PDR there is the run's end, not the link's),
    one row per bin from the first to the last message sent. A bin in range with no receipt is 0 %, and the
    bins add up to the PDR verdict (the same messages, the same rule; a partial bin is kept, marked).
    """
    cols = ["t_s", "sent", "received", "pdr_pct", "partial"]
    if not len(tx):
        return pd.DataFrame({c: [] for c in cols})
    send = tx[S.SEND_NS].to_numpy(dtype=np.int64)
    inside = np.zeros(len(send), dtype=bool)
    for a, b in intervals:
        inside |= (send >= a) & (send < b)
    k = np.floor((send - origin_ns) / 1e9).astype(int)
    got = set(rx[S.SEQ].tolist()) if len(rx) else set()
    frame = pd.DataFrame({"k": k, "seq": tx[S.SEQ].to_numpy(), "inside": inside})
    frame = frame[frame["inside"]].drop_duplicates("seq")
    frame["got"] = frame["seq"].isin(got)
    per = frame.groupby("k").agg(sent=("seq", "size"), received=("got", "sum"))
    bins = pd.DataFrame(index=pd.RangeIndex(int(k.min()), int(k.max()) + 1, name="k"))
    bins = bins.join(per).fillna(0).astype(int)
    out = pd.DataFrame({"t_s": bins.index.to_numpy(dtype=float), "sent": bins["sent"].to_numpy(),
                        "received": bins["received"].to_numpy()})
    with np.errstate(invalid="ignore", divide="ignore"):
        out["pdr_pct"] = np.where(out["sent"] > 0, 100.0 * out["received"] / out["sent"].where(out["sent"] > 0), np.nan)
    bin_end = origin_ns + (out["t_s"].to_numpy() + 1) * 1e9
    out["partial"] = bin_end > end_ns if end_ns is not None else False
    return out


# --- plots ---------------------------------------------------------------------------------------------------------

@dataclass
class _Plot:
    uri: str
    meta: dict

    def img(self, alt: str) -> str:
        return (f"<img alt='{html.escape(alt)}' data-plot='{html.escape(json.dumps(self.meta), quote=True)}' "
                f"src='{self.uri}'>")


def _fig(w: float = 9, h: float = 3.6, ncols: int = 1, **kw):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, ncols, figsize=(w, h), **kw)


def _marker(ax, x: float, **kw) -> None:
    """A vertical marker line; the gid lets ``_done`` find it and record where it stands."""
    ax.axvline(x, gid="marker", **kw)


def _done(name: str, fig, axes, origin_ns: int | None, **extra) -> _Plot:
    import matplotlib.pyplot as plt

    fig.canvas.draw()  # the limits matplotlib settles on are known once it has drawn
    meta = {"plot": name, "origin_ns": origin_ns, "axes": [], **extra,
            "legend": [t.get_text() for a in fig.axes if a.get_legend() for t in a.get_legend().get_texts()],
            "labelled": [label for a in fig.axes for label in a.get_legend_handles_labels()[1]]}
    for ax in np.atleast_1d(axes):
        markers = {str(ln.get_label()): float(np.asarray(ln.get_xdata(), dtype=float)[0])
                   for ln in ax.get_lines() if ln.get_gid() == "marker"}
        meta["axes"].append({"xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(),
                             "ylabels": [a.get_ylabel() for a in fig.axes if a is not ax and a.bbox.bounds ==
                                         ax.bbox.bounds],  # a twin axis's label
                             "xlim": [float(v) for v in ax.get_xlim()], "markers": markers})
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return _Plot("data:image/png;base64," + base64.b64encode(buf.getvalue()).decode(), meta)


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#777")
    ax.set_xticks([])
    ax.set_yticks([])


def _shade_out_of_range(ax, intervals: list[tuple[int, int]], origin_ns: int, lo_s: float, hi_s: float,
                        label: str) -> None:
    spans, t = [], lo_s
    for a, b in sorted(intervals):
        a_s, b_s = (a - origin_ns) / 1e9, (b - origin_ns) / 1e9
        if a_s > t:
            spans.append((t, a_s))
        t = max(t, b_s)
    if t < hi_s:
        spans.append((t, hi_s))
    for i, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color="#bbb", alpha=0.3, lw=0, label=label if i == 0 else None)


def _cp_cdf(rx: pd.DataFrame, direct: pd.DataFrame) -> _Plot:
    fig, ax = _fig()
    if len(rx):
        for cav, g in rx.groupby(S.CAV):
            v = np.sort(g[S.LATENCY_MS].to_numpy())
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=f"{cav} (Wi-Fi link, n={len(v)})")
        if len(direct):
            v = np.sort(direct[S.LATENCY_MS].to_numpy())
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=f"direct path (no link, n={len(v)})",
                    ls="--")
        _marker(ax, 10.0, color="r", lw=0.8, label="TR 22.886 SSMS: 10 ms")
        ax.set_xlabel("one-way CP latency (ms)")
        ax.set_ylabel("CDF (share of messages received)")
        ax.set_xlim(left=0, right=max(11.0, ax.get_xlim()[1]))
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP message received")
    fig.tight_layout()
    return _done("cp_cdf", fig, ax, None)


def _cp_series(rx: pd.DataFrame, state: pd.DataFrame, ranges: dict[str, list[tuple[int, int]]],
               origin: tuple[int | None, str], span_s: tuple[float, float]) -> _Plot:
    fig, ax = _fig()
    o, what = origin
    if len(rx) and o is not None:
        for cav, g in rx.groupby(S.CAV):
            ax.plot((g[S.RECV_NS] - o) / 1e9, g[S.LATENCY_MS], ".", ms=3, label=f"{cav} latency")
        ax.set_xlabel(f"time since {what} (s)")
        ax.set_ylabel("one-way CP latency (ms)")
        ax.set_xlim(*span_s)
        if len(ranges) == 1:
            _shade_out_of_range(ax, next(iter(ranges.values())), o, *span_s, "out of Wi-Fi range")
        if len(state):
            ax2 = ax.twinx()
            for cav, g in state.groupby(S.CAV):
                ax2.plot((g[S.WALL_NS] - o) / 1e9, g[S.DISTANCE_M], lw=1, alpha=0.6, color="C1",
                         label=f"{cav} distance")
            ax2.set_ylabel("distance to the RSU (m)")
            ax2.set_xlim(*span_s)
        # one legend for both y axes: the latency points, the shading and the distance curve (twin axes)
            ax.set_zorder(ax2.get_zorder() + 1)  # the latency points and the legend over the distance curve
            ax.patch.set_visible(False)
        handles = [h for a in ax.figure.axes for h in a.get_legend_handles_labels()[0]]
        ax.legend(handles=handles, fontsize=8, loc="upper left")
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP message received")
    fig.tight_layout()
    return _done("cp_series", fig, ax, o)


def _pdr_rate(bins: dict[str, pd.DataFrame], rx: pd.DataFrame, ranges: dict[str, list[tuple[int, int]]],
              origin: tuple[int | None, str], span_s: tuple[float, float], end_ns: int | None = None) -> _Plot:
    fig, ax = _fig()
    o, what = origin
    points: dict[str, dict[str, list]] = {}
    if o is not None and any(len(b) and b["sent"].sum() for b in bins.values()):
        partial_label = "partial last second (the run ended in it): not a drop"
        for cav, b in bins.items():
            b = b[b["sent"] > 0]  # bins out of range are left out (and shaded), bins in range with no receipt are 0
            part = b["partial"].astype(bool) if "partial" in b else pd.Series(False, index=b.index)
            whole = b[~part]
            line, = ax.plot(whole["t_s"] + 0.5, whole["pdr_pct"], "o-", ms=3,
                            label=f"{cav} PDR (sent in range, per 1 s)")
            if part.any():  # hollow, apart from the line: the last second is cut by the run's end
                ax.plot(b[part]["t_s"] + 0.5, b[part]["pdr_pct"], "o", ms=5, mfc="none", color=line.get_color(),
                        label=partial_label)
                partial_label = None
            points[cav] = {"t_s": b["t_s"].tolist(), "pdr_pct": b["pdr_pct"].tolist(), "sent": b["sent"].tolist(),
                           "partial": [float(t) for t in b[part]["t_s"]]}
        ax.set_ylim(0, 105)
        ax.set_ylabel("PDR per 1 s of send time (%)")
        ax.set_xlabel(f"time since {what} (s)")
        ax.set_xlim(*span_s)
        if len(ranges) == 1:
            _shade_out_of_range(ax, next(iter(ranges.values())), o, *span_s,
                                "out of Wi-Fi range (not counted)")
        if len(rx):
            ax2 = ax.twinx()
            w = np.floor((rx[S.RECV_NS].to_numpy() - o) / 1e9).astype(int)
            rate = rx.groupby(w)[S.BYTES].sum() * 8 / 1e6
            cut = (o + (rate.index.to_numpy() + 1) * 1e9 > end_ns) if end_ns else np.zeros(len(rate), bool)
            ax2.bar(rate.index[~cut] + 0.5, rate.to_numpy()[~cut], width=0.9, alpha=0.3, color="C2",
                    label="CP data rate received, all CAVs (Mbps)")
            if cut.any():  # the last second holds less than a second of traffic
                ax2.bar(rate.index[cut] + 0.5, rate.to_numpy()[cut], width=0.9, alpha=0.15, color="C2", hatch="//",
                        edgecolor="C2", label="data rate of the partial last second")
            ax2.set_ylabel("CP data rate received per 1 s (Mbps)")
            ax2.set_xlim(*span_s)
            ax.set_zorder(ax2.get_zorder() + 1)  # the PDR line over the bars
            ax.patch.set_visible(False)
        handles = [h for a in ax.figure.axes for h in a.get_legend_handles_labels()[0]]
        ax.legend(handles=handles, fontsize=8, loc="lower left")
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP message sent in range")
    fig.tight_layout()
    return _done("cp_pdr", fig, ax, o, points=points)


def _ns(v: Any) -> int | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return int(x) if np.isfinite(x) and x > 0 else None


def _download_timeline(chunks: pd.DataFrame, dls: pd.DataFrame, state: pd.DataFrame,
                       origin: tuple[int | None, str]) -> _Plot:
    """Two panels: the download within the run (s since the run's start: the CAV enters V2I range, asks, has
    the agent loaded, enters the 15 m range), and the transfer itself (ms since the first request)."""
    o, what = origin
    if not (len(chunks) and len(dls)) or o is None:
        fig, ax = _fig()
        _empty(ax, "no download in this run")
        fig.tight_layout()
        return _done("download", fig, ax, o)
    fig, (run_ax, zoom) = _fig(10, 4.2, ncols=2, gridspec_kw={"width_ratios": [3, 2]})
    t_req = int(dls[S.T_REQUEST_NS].min())
    ok = chunks[chunks[S.OUTCOME] == "ok"].sort_values(S.T_DONE_NS)
    for (cav, tr), g in ok.groupby([S.CAV, S.TRANSPORT]):
        mb = np.concatenate([[0.0], g[S.BYTES].cumsum().to_numpy() / 1e6])  # from 0 B at the first request
        t = np.concatenate([[t_req], g[S.T_DONE_NS].to_numpy()])
        run_ax.step((t - o) / 1e9, mb, where="post", label=f"{cav} via {tr}")
        zoom.step((t - t_req) / 1e6, mb, where="post", label=f"{cav} via {tr}")
    bad = chunks[chunks[S.OUTCOME] != "ok"]
    if len(bad):
        zoom.plot((bad[S.T_DONE_NS] - t_req) / 1e6, np.zeros(len(bad)), "rx", label=f"retries ({len(bad)})")
    run_x, zoom_x = [0.0], [0.0]
    for _, d in dls.iterrows():
        cav = d[S.CAV]
        marks = [(S.ENTERED_RANGE_NS, "C7", "-.", "enters V2I range"), (S.T_REQUEST_NS, "C0", "-", "asks"),
                 (S.T_LOADED_NS, "g", "--", "agent loaded")]
        for col, color, ls, text in marks:
            t = _ns(d.get(col))
            if t is None:
                continue
            _marker(run_ax, (t - o) / 1e9, color=color, ls=ls, lw=1, label=f"{cav} {text} ({(t - o) / 1e9:.2f} s)")
            run_x.append((t - o) / 1e9)
        for col, color, ls, text in ((S.T_LAST_BYTE_NS, "C1", ":", "last byte"), (S.T_LOADED_NS, "g", "--",
                                                                                  "agent loaded")):
            t = _ns(d.get(col))
            if t is None:
                continue
            x = (t - t_req) / 1e6
            _marker(zoom, x, color=color, ls=ls, lw=1, label=f"{cav} {text} ({x:.1f} ms)")
            zoom_x.append(x)
        if len(state) and S.IN_LOCAL_RANGE in state:
            inside = state[(state[S.CAV] == cav) & state[S.IN_LOCAL_RANGE].astype(bool)]
            if len(inside):
                t = (int(inside[S.WALL_NS].min()) - o) / 1e9
                _marker(run_ax, t, color="k", ls=":", lw=1.2, label=f"{cav} enters the 15 m range ({t:.2f} s)")
                run_x.append(t)
    if len(ok):
        run_x.append((ok[S.T_DONE_NS].max() - o) / 1e9)
        zoom_x.append((ok[S.T_DONE_NS].max() - t_req) / 1e6)
    for ax, xs in ((run_ax, run_x), (zoom, zoom_x)):
        lo, hi = min(xs), max(xs)
        pad = max(0.05 * (hi - lo), 1e-3)
        ax.set_xlim(lo - pad, hi + pad)  # every marker inside its axes
        ax.set_ylabel("bytes received (MB)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="upper left")
    run_ax.set_xlabel(f"time since {what} (s)")
    zoom.set_xlabel("time since the download request (ms)")
    run_ax.set_title("the download within the run", fontsize=9)
    zoom.set_title("the transfer", fontsize=9)
    fig.tight_layout()
    return _done("download", fig, (run_ax, zoom), o, zoom_origin_ns=t_req)


def _inference(state: pd.DataFrame) -> _Plot:
    fig, ax = _fig(6, 3.2)
    v = state[S.INFERENCE_MS].dropna().to_numpy() if len(state) and S.INFERENCE_MS in state else np.zeros(0)
    if len(v):
        ax.hist(v, bins=40)
        p99 = float(np.percentile(v, 99))
        _marker(ax, p99, color="r", lw=1, label=f"p99 {p99:.3f} ms")
        ax.set_xlim(left=0, right=max(ax.get_xlim()[1], p99 * 1.05))
        ax.set_xlabel("inference per control step: encode + policy + decode (ms)")
        ax.set_ylabel("control steps (count)")
        ax.legend(fontsize=8)
    else:
        _empty(ax, "the local agent drove no step in this run")
    fig.tight_layout()
    return _done("inference", fig, ax, None)


# --- tables --------------------------------------------------------------------------------------------------------

#: column -> header with its unit, for the run's tables shown on the page (a count says "count")
_HEADERS = {
    # names and words: readable, no column identifier on the page (the CSV files keep those)
    S.CAV: "CAV", S.NAME: "agent", S.OK: "ok (yes/no)", S.ENDED_BY: "ended by", S.COMPLETED: "completed (yes/no)",
    "route": "route (#)", "agent": "agent", "mode": "mode",
    S.BYTES: "bytes (B)", S.LATENCY_TO_LAST_BYTE_MS: "to last byte (ms)", S.LATENCY_TO_LOADED_MS: "to loaded (ms)",
    S.RATE_MBPS: "data rate (Mbps)", S.RETRIES: "retries (count)", S.FAILOVERS: "failovers (count)",
    S.TRAVEL_TIME_S: "travel time in 15 m (s)", S.LOCAL_STEPS: "local-agent steps (count)",
    S.STEPS: "steps (count)", S.NORMALIZED_REWARD: "normalized reward (0-1)", S.MEAN_SAFETY: "mean safety (0-1)",
    S.MIN_TTC_S: "min TTC (s)", S.COLLISIONS: "collisions (count)", S.DRIVE_COLLISIONS: "drive collisions (count)",
    S.NEAR_MISSES: "near misses (count)", S.CONTROL_MISSES: "control misses (count)",
    # an experiment folder's summary.csv (testbed.drive)
    "safety_change_pct": "safety change (%)", "safety_ci_lo": "safety CI low (%)", "safety_ci_hi": "safety CI high (%)",
    "paper_safety_pct": "paper safety (%)", "travel_time_change_pct": "travel time change (%)",
    "travel_time_ci_lo": "travel time CI low (%)", "travel_time_ci_hi": "travel time CI high (%)",
    "paper_travel_time_pct": "paper travel time (%)", "pairs": "pairs (count)",
    # the emulator's own error per link (link_timing, testbed.runs.measure.LinkTiming)
    "packets": "packets (count)", "delivered": "delivered (count)", "emulated_drops": "emulated drops (count)",
    "kernel_drops": "kernel drops (count)", "send_errors": "send errors (count)", "late": "late (count)",
    "late_after_ms": "late after (ms)", "err_p50_ms": "error p50 (ms)", "err_p99_ms": "error p99 (ms)",
    "err_max_ms": "error max (ms)",
}


def _text(v: Any) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _table(rows: list[dict[str, Any]], cls: Callable[[dict], str] | None = None, left: Iterable[str] = (),
           table_id: str = "") -> str:
    if not rows:
        return "<p class='note'>none</p>"
    cols, left = list(rows[0]), set(left)
    head = "".join(f"<th class='{'l' if c in left else ''}'>{html.escape(_HEADERS.get(c, c))}</th>" for c in cols)
    body = []
    for r in rows:
        cells = "".join(f"<td class='{('l id' if k in _IDS else 'l w') if k in left else 'num'}'>"
                        f"{html.escape(_text(r[k]))}</td>" for k in cols)
        body.append(f"<tr class='{cls(r) if cls else ''}'>{cells}</tr>")
    tid = f" id='{table_id}'" if table_id else ""
    return f"<table{tid}><tr>{head}</tr>{''.join(body)}</table>"


#: columns that name a thing (kept on one line: "cav-1" is not broken at its hyphen)
_IDS = frozenset({S.CAV, S.NAME, S.RSU, "route", "agent", "link"})

_MEASURED = (("min", "min"), ("mean", "mean"), ("p50", "p50"), ("p99", "p99"), ("max", "max"))


def _verdict_table(verdicts: list) -> str:
    """One row per requirement row: every measured statistic (and the paper's figure) with the row's unit."""
    # fixed layout: the columns share the page's width by these shares and wrap inside it, whatever the text
    widths = (12, 8, 6, 6, 6, 6, 6, 5.5, 7.5, 6, 6.5)
    cols = "<colgroup>" + "".join(f"<col style='width:{w}%'>" for w in widths) + "<col></colgroup>"
    head = (cols + "<tr><th class='l' rowspan='2'>set / row</th><th class='l' rowspan='2'>requirement</th>"
            "<th colspan='5' class='c'>measured, in the row's unit</th><th rowspan='2'>samples (n)</th>"
            "<th class='l' rowspan='2'>verdict</th><th rowspan='2' data-measured='1'>paper</th>"
            "<th rowspan='2' id='emulator-error-head'>emulator error (ms, or packets lost)</th>"
            "<th class='reason' rowspan='2'>reason</th></tr><tr>"
            + "".join(f"<th data-measured='1'>{t}</th>" for _, t in _MEASURED) + "</tr>")
    body = []
    for v in verdicts:
        r, row = v.requirement, v.row()
        unit = html.escape(str(r.unit))
        cls = {"pass": "pass", "fail": "fail", "not applicable": "na", AT_RISK: "risk", VOID: "void"}.get(
            row["verdict"], "nm")

        def num(x: Any, unit: str = unit) -> str:
            t = _text(x)
            return f"<td class='num' data-unit='{unit}'>{html.escape(t)}{'' if t == '-' else ' ' + unit}</td>"

        req = html.escape(str(row["requirement"]))
        if row.get("derived"):
            req += " <span class='note' title='derived, not stated by the source'>(derived)</span>"
        reason = str(row["reason"]) + (f"; {row['other_end']}" if row.get("other_end") else "")
        body.append(f"<tr class='{cls}'><td class='l w'><span class='set'>{html.escape(str(row['set']))}</span><br>"
                    f"{html.escape(str(row['id']))}</td><td class='l'>{req}</td>"
                    + "".join(num(row.get(f"measured_{k}")) for k, _ in _MEASURED)
                    + f"<td class='num'>{html.escape(_text(row.get('measured_n')))}</td>"
                    f"<td class='l v'>{html.escape(str(row['verdict']))}</td>{num(row.get('paper'))}"
                    f"{_emulator_cell(v)}<td class='reason'>{html.escape(reason)}</td></tr>")
    return f"<table id='verdicts'>{head}{''.join(body)}</table>"


def _emulator_cell(v: Any) -> str:
    """The emulator's error weighed against the row (ms; a reliability: the packets the emulator lost by its own
    fault), "not measured" for a row whose run did not measure it, "-" where no emulated link is crossed."""
    if v.emulator_error_ms is not None:
        text = f"{_text(float(v.emulator_error_ms))} ms"
    elif v.emulator_faults is not None:
        text = f"{v.emulator_faults} packets lost"
    else:
        text = "not measured" if v.emulator.startswith("emulator error not measured") else "-"
    return (f"<td class='num emu' data-emulator='{html.escape(text, quote=True)}' "
            f"title='{html.escape(v.emulator, quote=True)}'>{html.escape(text)}</td>")


def _emulator_table(e) -> str:
    """The emulator's own timing error per link (``testbed.runs.measure.EmulatorError``), or why there is none."""
    if not e.measured:
        return f"<p class='note' id='emulator-error'>{html.escape(e.note)}</p>"
    return ("<p class='note'>Actual minus scheduled egress of each packet the relays sent on, per link, direction "
            "and transport (the links node's <code>link_timing</code>). Kernel drops (datagrams the kernel dropped "
            "before the relay read them), send errors and late packets are the emulator's own faults, counted apart "
            "from the emulated loss. A latency verdict closer to its limit than this error is at risk; one whose "
            "error reaches the threshold is void.</p>"
            + _table(e.rows(), left=("link", "direction", "transport"), table_id="emulator-error"))


# --- the page ------------------------------------------------------------------------------------------------------

def _wifi_error(e, cav: str) -> str | None:
    """"0.47 / 1.2": the emulator's error on the CAV's Wi-Fi link, UDP, down (what its CP crossed); None without."""
    rows = [r for r in e.links if r.matches((f"{cav}.wifi", "down", "udp"))]
    if not rows or rows[0].error_ms("p99") is None:
        return None
    return f"{_text(rows[0].error_ms('p99'))} / {_text(rows[0].error_ms('max'))}"


def _cp_table(m) -> str:
    """CP per CAV as the verdicts measured it (``testbed.runs.measure``), every figure with its unit."""
    rows = []
    for cav, c in m.cavs.items():
        lat, ld = c.latency_ms, c.link_delay_ms
        rate = c.rate_per_s_mbps
        rows.append({S.CAV: cav, "PDR in range (%)": None if c.pdr is None else 100 * c.pdr,
                     "received / sent in range (count)": f"{c.received_in_range} / {c.sent_in_range}",
                     "time in range (s)": c.in_range_s,
                     "latency p50 (ms)": float(np.percentile(lat, 50)) if len(lat) else None,
                     "latency p99 (ms)": float(np.percentile(lat, 99)) if len(lat) else None,
                     "latency max (ms)": float(lat.max()) if len(lat) else None,
                     "link delay p50 (ms)": float(np.percentile(ld, 50)) if len(ld) else None,
                     "emulator error p99 / max (ms)": _wifi_error(m.emulator, cav),
                     "data rate mean (Mbps)": float(rate.mean()) if len(rate) else None,
                     "data rate peak (Mbps)": float(rate.max()) if len(rate) else None})
    notes = []
    if len(m.direct_latency_ms):
        d = m.direct_latency_ms
        notes.append(f"direct path (middleware and Python, no link): p50 {np.percentile(d, 50):.3f} ms, "
                     f"p99 {np.percentile(d, 99):.3f} ms")
    if m.capacity:
        cap = m.capacity
        notes.append(f"link capacity probe (before the drive, saturating): {_text(cap.get('mbps'))} Mbps, 100 ms "
                     f"windows {_text(cap.get('window_min_mbps'))}-{_text(cap.get('window_max_mbps'))} Mbps, "
                     f"offered {_text(cap.get('offered_mbps'))} Mbps")
    if m.rejected:
        notes.append(f"CP messages the CAVs rejected: {m.rejected}")
    return (_table(rows, left=(S.CAV,)) + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes))


#: the parts of ``write_report`` its progress display counts: the verdicts, the measures, the tables, each plot
REPORT_PARTS = ("verdicts", "measures", "tables", "plot: CP latency CDF", "plot: CP latency over time",
                "plot: PDR and data rate", "plot: download timeline", "plot: inference")


def write_report(run_dir: str | Path, out_dir: str | Path, experiment: str | Path | None = None,
                 progress: bool = False) -> Path:
    """Write ``out_dir/index.html`` and a CSV of every table of the run folder; return the page's path.

    The run is read once (``testbed.runs.reader.open_run``); the verdicts are the rows ``ldt kpi check`` judges
    (``testbed.kpi.commands.evaluate``). An incomplete run still gets its page, under an INCOMPLETE banner that
    names what is missing. ``progress``: the parts done (``REPORT_PARTS``) and the time left on stderr
    (``testbed.progress``; ~10 s here, several times that on a loaded host).
    """
    from testbed.progress import JobProgress

    if experiment is not None and not (Path(experiment) / "results.csv").is_file():
        raise UserError(f"--experiment {Path(experiment)}: no results.csv (an ldt experiment hil output folder?)")
    # no line before the run folder is read: a folder that is not a run stays a one-line error
    with JobProgress("report", total=len(REPORT_PARTS), unit="parts", enabled=progress, step=REPORT_PARTS[0],
                     first_line=False) as bar:
        return _write_report(Path(run_dir), Path(out_dir), experiment, bar)


def _write_report(run_dir: Path, out: Path, experiment: str | Path | None, bar) -> Path:
    from testbed.kpi.commands import evaluate
    from testbed.runs.measure import LinkTiming, measure
    from testbed.runs.reader import open_run

    run = open_run(run_dir)  # UserError for a folder that is not a run
    done = run.completeness()
    verdicts, cons = evaluate(run)
    bar.advance(1, step=REPORT_PARTS[1])
    out.mkdir(parents=True, exist_ok=True)
    measured = measure(run)
    bar.advance(1, step=REPORT_PARTS[2])
    names = (S.CP_RX, S.CP_TX, S.CP_DIRECT, S.CP_REJECTS, S.CAV_STATE, S.DOWNLOADS, S.DOWNLOAD_CHUNKS, S.CAPACITY,
             S.WORLD_TICKS, S.PASSES, S.LINK_STATE)
    tables = {name: run.table(name) for name in names}
    rows = [v.row() for v in verdicts]
    pd.DataFrame(rows).to_csv(out / "verdicts.csv", index=False)
    pd.DataFrame(measured.emulator.rows(), columns=list(LinkTiming.COLUMNS)).to_csv(out / "emulator_error.csv",
                                                                                  index=False)
    pd.DataFrame(cons).to_csv(out / "consistency.csv", index=False)
    for name, df in tables.items():
        df.to_csv(out / f"{name}.csv", index=False)
    bar.advance(1, step=REPORT_PARTS[3])
    meta = run.meta or {}
    verdict = replace(overall([r["verdict"] for r in rows], done.missing),
                      exit_code=2 if done.missing else exit_code(verdicts))
    drive_html = "<p class='note'>no experiment folder given (<code>ldt report RUN --experiment runs/hil</code>)</p>"
    if experiment is not None:
        exp = Path(experiment)
        df = pd.read_csv(exp / "results.csv")  # write_report checked that it is there
        df.to_csv(out / "experiment_results.csv", index=False)
        parts = []
        for p in sorted(exp.glob("fig-route-*.png")):
            parts.append(f"<img alt='{html.escape(p.stem)}' src='data:image/png;base64,"
                         f"{base64.b64encode(p.read_bytes()).decode()}'>")
        if (exp / "summary.csv").is_file():
            s = pd.read_csv(exp / "summary.csv")
            s.to_csv(out / "experiment_summary.csv", index=False)
            keep = [c for c in ("route", "agent", "pairs", "mode", "safety_change_pct", "safety_ci_lo", "safety_ci_hi",
                                "paper_safety_pct", "travel_time_change_pct", "travel_time_ci_lo", "travel_time_ci_hi",
                                "paper_travel_time_pct") if c in s]
            parts.append(_table(s[keep].to_dict(orient="records"), left=("route", "agent", "mode")))
        drive_html = "".join(parts) or "<p class='note'>the experiment folder has no figures</p>"

    passes = tables[S.PASSES]
    pass_html = ""
    if len(passes):  # this run's closed-loop passes, measured by the world on ground truth
        cols = [c for c in (S.CAV, S.ENDED_BY, S.TRAVEL_TIME_S, S.LOCAL_STEPS, S.STEPS, S.NORMALIZED_REWARD,
                            S.MEAN_SAFETY, S.MIN_TTC_S, S.COLLISIONS, S.DRIVE_COLLISIONS, S.NEAR_MISSES, S.COMPLETED,
                            S.CONTROL_MISSES) if c in passes]
        pass_html = ("<p>This run's pass through the 15 m local driving range (the world's measure, on ground "
                     "truth):</p>" + _table(passes[cols].to_dict(orient="records"), left=(S.CAV, S.ENDED_BY)))

    origin = run_origin(meta, tables)
    end = _end_ns(tables)
    ranges = {cav: run.cp_intervals(cav) for cav in run.cavs}
    bins = {}
    tx_all, rx_all = tables[S.CP_TX], tables[S.CP_RX]
    for cav, c in run.cavs.items():
        tx = tx_all[tx_all[S.NODE] == c.rsu] if len(tx_all) else tx_all
        rx = rx_all[rx_all[S.CAV] == cav] if len(rx_all) else rx_all
        if origin[0] is not None:
            bins[cav] = cp_pdr_per_second(tx, rx, ranges[cav], origin[0], end or None)
    if bins:
        pd.concat([b.assign(cav=cav) for cav, b in bins.items()]).to_csv(out / "cp_pdr_per_second.csv", index=False)
    first = [float(b["t_s"].min()) for b in bins.values() if len(b)]
    span = (min([0.0, *first]), max(1.0, (end - origin[0]) / 1e9 if origin[0] is not None and end else 1.0))
    makers = {
        "cdf": lambda: _cp_cdf(rx_all, tables[S.CP_DIRECT]),
        "series": lambda: _cp_series(rx_all, tables[S.CAV_STATE], ranges, origin, span),
        "pdr": lambda: _pdr_rate(bins, rx_all, ranges, origin, span, end or None),
        "download": lambda: _download_timeline(tables[S.DOWNLOAD_CHUNKS], tables[S.DOWNLOADS], tables[S.CAV_STATE],
                                               origin),
        "inference": lambda: _inference(tables[S.CAV_STATE]),
    }
    plots = {}
    for i, (key, make) in enumerate(makers.items()):
        plots[key] = make()
        bar.advance(1, step=REPORT_PARTS[4 + i] if 4 + i < len(REPORT_PARTS) else "the page")
    dls = tables[S.DOWNLOADS]
    dl_cols = [c for c in (S.CAV, S.NAME, S.OK, S.REASON, S.BYTES, S.LATENCY_TO_LAST_BYTE_MS, S.LATENCY_TO_LOADED_MS,
                           S.RATE_MBPS, S.RETRIES, S.FAILOVERS) if c in dls]
    scenario = meta.get("scenario", {})
    title = f"LDT testbed run: {html.escape(str(scenario.get('name', run_dir.name)))}"
    origin_note = (f"Every time axis counts from {origin[1]}" + (" (run.json go_ns)" if meta.get("go_ns") else "")
                   + ".") if origin[0] is not None else ""
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>{_STYLE}</style>
<script>{_CHECK}</script></head>
<body>
<h1>{title}</h1>
{_banner(verdict)}
<p class="note">run folder {html.escape(str(run_dir))} · status {html.escape(str(done.status))}
 · started {html.escape(str(meta.get('started', '?')))}
 · zenoh {html.escape(str(meta.get('versions', {}).get('eclipse-zenoh', '?')))}
 · host {html.escape(str(meta.get('host', {}).get('hostname', '?')))}</p>
<h2>KPI conformance</h2>
<p class="note">A range is judged at its strict end; not measured is never a pass. Every measured value is in its
row's unit. The emulator error is the relays' own timing error on the links the row's samples crossed, weighed
against the judged statistic (a reliability: the packets the emulator lost by its own fault); a verdict closer to
its limit than it is at risk, one whose error reaches the threshold void.</p>
{_verdict_table(verdicts)}
<p class="note">{'<br>'.join(html.escape(f"{c['set']}: {c['text']}") for c in cons)}</p>
<h2>Emulator timing error</h2>
{_emulator_table(measured.emulator)}
<h2>Cooperative perception</h2>
{_cp_table(measured)}
<p class="note">{html.escape(origin_note)} PDR: per 1 s of send time, over the messages sent while the CAV was in
its Wi-Fi link's range (the PDR verdict's rule: the points add up to it); a second in range with no receipt is 0 %;
seconds out of range are shaded and not counted. The last second, cut by the run's end, is drawn hollow (and its data
rate hatched) and marked partial in cp_pdr_per_second.csv: its last messages had no time to arrive before the
receivers stopped, so a lower value there is the run ending, not a drop.</p>
{plots['cdf'].img('CP latency CDF')}
{plots['series'].img('CP latency and distance over time')}
{plots['pdr'].img('PDR and data rate over time')}
<h2>Agent download</h2>
{_table(dls[dl_cols].to_dict(orient='records') if len(dls) else [], left=(S.CAV, S.NAME, S.OK, S.REASON))}
{plots['download'].img('download timeline')}
<h2>Driving results</h2>
{pass_html}
{drive_html}
<h2>Inference timing</h2>
{plots['inference'].img('inference histogram')}
<p class="note">CSV files of every table lie beside this page.</p>
</body></html>
"""
    path = out / "index.html"
    path.write_text(doc, encoding="utf-8")
    return path
