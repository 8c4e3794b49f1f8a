"""``ldt report RUN_DIR``: a self-contained HTML report of a run, and CSV files of every table.

``index.html`` needs nothing but itself: the plots are PNGs embedded as data
URIs, the style is inline, there is no script from elsewhere. It holds the
verdict table (``ldt kpi check``), the CP latency CDF and its time series
against the CAV's distance to the RSU, PDR and data rate over time, the
download timeline (bytes per link over time, retries, the moment the agent
was loaded against the moment the CAV entered the local driving range), the
driving results (box plots of an experiment folder, ``--experiment``), and the
inference timing histogram. A small inline script records whether every image
loaded and any script error, in ``data-`` attributes of ``<body>``: the tests
read them from headless Chromium's DOM.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from testbed.errors import UserError

__all__ = ["write_report"]

_STYLE = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{font-size:1.5em}h2{font-size:1.15em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.75em;width:100%}td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}
th{background:#f4f4f4}td.l,th.l{text-align:left}.pass{background:#e6f4e6}.fail{background:#fbe3e3}
.nm{background:#f0f0f0}img{max-width:100%;border:1px solid #eee}.note{color:#666;font-size:.85em}
"""

_CHECK = """
window.__errors=[];window.addEventListener('error',function(e){window.__errors.push(String(e.message||e))});
var _ce=console.error;console.error=function(){window.__errors.push(Array.prototype.join.call(arguments,' '));
_ce.apply(console,arguments)};
window.addEventListener('load',function(){var imgs=document.images,ok=0;
for(var i=0;i<imgs.length;i++){if(imgs[i].complete&&imgs[i].naturalWidth>0)ok++}
document.body.setAttribute('data-images',imgs.length);document.body.setAttribute('data-images-loaded',ok);
document.body.setAttribute('data-errors',window.__errors.length);
document.body.setAttribute('data-error-text',window.__errors.join(' | '))});
"""


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _fig(w: float = 9, h: float = 3.6):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(w, h))


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#777")
    ax.set_xticks([])
    ax.set_yticks([])


def _cp_cdf(rx: pd.DataFrame, direct: pd.DataFrame) -> str:
    fig, ax = _fig()
    if len(rx):
        for cav, g in rx.groupby("cav"):
            v = np.sort(g["latency_ms"].to_numpy())
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=f"{cav} (Wi-Fi link)")
        if len(direct):
            v = np.sort(direct["latency_ms"].to_numpy())
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label="direct path (no link)", ls="--")
        ax.axvline(10.0, color="r", lw=0.8, label="TR 22.886 SSMS: 10 ms")
        ax.set_xlabel("one-way CP latency (ms)")
        ax.set_ylabel("CDF")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP message received")
    fig.tight_layout()
    return _png(fig)


def _cp_series(rx: pd.DataFrame, state: pd.DataFrame) -> str:
    fig, ax = _fig()
    if len(rx):
        t0 = rx["recv_ns"].min()
        for cav, g in rx.groupby("cav"):
            ax.plot((g["recv_ns"] - t0) / 1e9, g["latency_ms"], ".", ms=3, label=f"{cav} latency")
        ax.set_xlabel("time since the first CP message (s)")
        ax.set_ylabel("latency (ms)")
        if len(state):
            ax2 = ax.twinx()
            for cav, g in state.groupby("cav"):
                ax2.plot((g["wall_ns"] - t0) / 1e9, g["distance_m"], lw=1, alpha=0.6, label=f"{cav} distance")
            ax2.set_ylabel("distance to the RSU (m)")
            ax2.set_xlim(ax.get_xlim())
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP message received")
    fig.tight_layout()
    return _png(fig)


def _pdr_rate(rx: pd.DataFrame, tx: pd.DataFrame) -> str:
    fig, ax = _fig()
    if len(rx) and len(tx):
        t0 = tx["send_ns"].min()
        w_tx = ((tx["send_ns"] - t0) // 1_000_000_000).astype(int)
        w_rx = ((rx["send_ns"] - t0) // 1_000_000_000).astype(int)
        cavs = rx["cav"].unique()
        sent = tx.groupby(w_tx).size()
        for cav in cavs:
            got = rx[rx["cav"] == cav].groupby(w_rx[rx["cav"] == cav])["seq"].nunique()
            win = got.index
            ax.plot(win, 100 * got / sent.reindex(win).to_numpy(), "o-", ms=3, label=f"{cav} PDR (of all sent)")
        ax.set_ylim(0, 105)
        ax.set_ylabel("PDR per 1 s (%)")
        ax.set_xlabel("time since the first CP message (s)")
        ax2 = ax.twinx()
        rate = rx.groupby(w_rx)["bytes"].sum() * 8 / 1e6
        ax2.bar(rate.index, rate.to_numpy(), alpha=0.25, color="gray", label="CP data rate, all CAVs")
        ax2.set_ylabel("CP data rate (Mbps)")
        ax.legend(fontsize=8, loc="lower left")
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no CP traffic")
    fig.tight_layout()
    return _png(fig)


def _download_timeline(chunks: pd.DataFrame, dls: pd.DataFrame, state: pd.DataFrame) -> str:
    fig, ax = _fig()
    if len(chunks) and len(dls):
        t0 = int(dls["t_request_ns"].min())
        ok = chunks[chunks["outcome"] == "ok"].sort_values("t_done_ns")
        for (cav, tr), g in ok.groupby(["cav", "transport"]):
            ax.step((g["t_done_ns"] - t0) / 1e6, g["bytes"].cumsum() / 1e6, where="post", label=f"{cav} via {tr}")
        bad = chunks[chunks["outcome"] != "ok"]
        if len(bad):
            ax.plot((bad["t_done_ns"] - t0) / 1e6, np.zeros(len(bad)), "rx", label=f"retries ({len(bad)})")
        for _, d in dls.iterrows():
            if d.get("t_loaded_ns") and np.isfinite(d.get("t_loaded_ns")):
                ax.axvline((d["t_loaded_ns"] - t0) / 1e6, color="g", ls="--", lw=1, label=f"{d['cav']} agent loaded")
            if len(state):
                inside = state[(state["cav"] == d["cav"]) & state["in_local_range"]]
                if len(inside):
                    ax.axvline((inside["wall_ns"].min() - t0) / 1e6, color="k", ls=":", lw=1,
                               label=f"{d['cav']} enters the 15 m range ({(inside['wall_ns'].min() - t0) / 1e9:.1f} s)")
        ax.set_xlabel("time since the download request (ms)")
        ax.set_ylabel("bytes received (MB)")
        ax.set_xlim(left=0, right=max(1.0, (ok["t_done_ns"].max() - t0) / 1e6 * 1.3) if len(ok) else None)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    else:
        _empty(ax, "no download in this run")
    fig.tight_layout()
    return _png(fig)


def _inference(state: pd.DataFrame) -> str:
    fig, ax = _fig(6, 3.2)
    v = state["inference_ms"].dropna().to_numpy() if len(state) and "inference_ms" in state else np.zeros(0)
    if len(v):
        ax.hist(v, bins=40)
        ax.axvline(np.percentile(v, 99), color="r", lw=1, label=f"p99 {np.percentile(v, 99):.3f} ms")
        ax.set_xlabel("inference per control step: encode + policy + decode (ms)")
        ax.set_ylabel("steps")
        ax.legend(fontsize=8)
    else:
        _empty(ax, "the local agent drove no step in this run")
    fig.tight_layout()
    return _png(fig)


def _table(rows: list[dict[str, Any]], cls=None, left=()) -> str:
    if not rows:
        return "<p class='note'>none</p>"
    cols = list(rows[0])
    head = "".join(f"<th class='{'l' if c in left else ''}'>{html.escape(str(c))}</th>" for c in cols)
    body = []
    for r in rows:
        c = cls(r) if cls else ""
        cells = []
        for k in cols:
            v = r[k]
            text = f"{v:.4g}" if isinstance(v, float) and np.isfinite(v) else ("-" if v is None or (
                isinstance(v, float) and not np.isfinite(v)) else str(v))
            cells.append(f"<td class='{'l' if k in left else ''}'>{html.escape(text)}</td>")
        body.append(f"<tr class='{c}'>{''.join(cells)}</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def write_report(run_dir: str | Path, out_dir: str | Path, experiment: str | Path | None = None) -> Path:
    from testbed.kpi.commands import evaluate
    from testbed.nodes.summary import format_summary, summarize
    from testbed.nodes.tables import read_table

    run_dir, out = Path(run_dir), Path(out_dir)
    verdicts, cons = evaluate(run_dir)  # UserError for a folder that is not a run
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(run_dir)
    tables = {name: read_table(run_dir, name) for name in ("cp_rx", "cp_tx", "cp_direct", "cp_rejects", "cav_state",
                                                           "downloads", "download_chunks", "capacity", "world_ticks",
                                                           "passes")}
    rows = [v.row() for v in verdicts]
    pd.DataFrame(rows).to_csv(out / "verdicts.csv", index=False)
    pd.DataFrame(cons).to_csv(out / "consistency.csv", index=False)
    for name, df in tables.items():
        df.to_csv(out / f"{name}.csv", index=False)
    meta = {}
    if (run_dir / "run.json").is_file():
        meta = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    drive_html = "<p class='note'>no experiment folder given (<code>ldt report RUN --experiment runs/hil</code>)</p>"
    if experiment is not None:
        exp = Path(experiment)
        res = exp / "results.csv"
        if not res.is_file():
            raise UserError(f"--experiment {exp}: no results.csv (an ldt experiment hil output folder?)")
        df = pd.read_csv(res)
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
            parts.append(_table(s[keep].to_dict(orient="records"), left=("agent", "mode")))
        drive_html = "".join(parts) or "<p class='note'>the experiment folder has no figures</p>"

    passes = tables["passes"]
    pass_html = ""
    if len(passes):  # this run's closed-loop passes, measured by the world on ground truth
        cols = [c for c in ("cav", "ended_by", "travel_time_s", "local_steps", "steps", "normalized_reward",
                            "mean_safety", "min_ttc_s", "collisions", "drive_collisions", "near_misses", "completed",
                            "control_misses") if c in passes]
        pass_html = ("<p>This run's pass through the 15 m local driving range (the world's measure, on ground "
                     "truth):</p>" + _table(passes[cols].to_dict(orient="records"), left=("cav", "ended_by")))

    def vclass(r):
        return {"pass": "pass", "fail": "fail"}.get(r["verdict"], "nm")

    vt = [{k: r[k] for k in ("set", "id", "requirement", "measured_min", "measured_mean", "measured_p50",
                               "measured_p99", "measured_max", "measured_n", "verdict", "reason", "paper")}
          for r in rows]
    n_fail = sum(r["verdict"] == "fail" for r in rows)
    n_nm = sum(r["verdict"] == "not measured" for r in rows)
    imgs = {
        "cdf": _cp_cdf(tables["cp_rx"], tables["cp_direct"]),
        "series": _cp_series(tables["cp_rx"], tables["cav_state"]),
        "pdr": _pdr_rate(tables["cp_rx"], tables["cp_tx"]),
        "download": _download_timeline(tables["download_chunks"], tables["downloads"], tables["cav_state"]),
        "inference": _inference(tables["cav_state"]),
    }
    title = f"LDT testbed run: {html.escape(str(meta.get('scenario', {}).get('name', run_dir.name)))}"
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>{_STYLE}</style>
<script>{_CHECK}</script></head>
<body>
<h1>{title}</h1>
<p class="note">run folder {html.escape(str(run_dir))} · status {html.escape(str(meta.get('status', '?')))}
 · started {html.escape(str(meta.get('started', '?')))} · zenoh {html.escape(str(meta.get('versions', {}).get('eclipse-zenoh', '?')))}
 · host {html.escape(str(meta.get('host', {}).get('hostname', '?')))}</p>
<h2>KPI conformance</h2>
<p>{len(rows) - n_fail - n_nm} pass, {n_fail} fail, {n_nm} not measured (a range is judged at its strict end; not measured is never a pass).</p>
{_table(vt, vclass, left=("set", "id", "requirement", "verdict", "reason"))}
<p class="note">{'<br>'.join(html.escape(f"{c['set']}: {c['text']}") for c in cons)}</p>
<h2>Cooperative perception</h2>
<pre>{html.escape(format_summary(summary))}</pre>
<img alt="CP latency CDF" src="{imgs['cdf']}">
<img alt="CP latency and distance over time" src="{imgs['series']}">
<img alt="PDR and data rate over time" src="{imgs['pdr']}">
<h2>Agent download</h2>
{_table(tables['downloads'][[c for c in ('cav', 'name', 'ok', 'reason', 'bytes', 'latency_to_last_byte_ms', 'latency_to_loaded_ms', 'rate_mbps', 'retries', 'failovers') if c in tables['downloads']]].to_dict(orient='records') if len(tables['downloads']) else [], left=('cav', 'name', 'reason'))}
<img alt="download timeline" src="{imgs['download']}">
<h2>Driving results</h2>
{pass_html}
{drive_html}
<h2>Inference timing</h2>
<img alt="inference histogram" src="{imgs['inference']}">
<p class="note">CSV files of every table lie beside this page.</p>
</body></html>
"""
    path = out / "index.html"
    path.write_text(doc, encoding="utf-8")
    return path
