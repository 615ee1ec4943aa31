"""The study's plots (matplotlib) and its one-page, self-contained HTML report.

``write_report(out_dir)`` reads ``DIR/results.parquet``, writes ``DIR/summary.json``
(:func:`ctbot.study.run.summarise`), ``DIR/study.png`` (success rate, and TRE80 median and
95th percentile of the accepted cases, against each setting: pixel size, slab, gantry
tilt, dose, clutter, where the slice cuts the rods; one line per chain) and
``DIR/report.html`` (the figures, the table per chain, the reasons cases were not
accepted, the plot embedded as a data: URI so that the page stands alone).
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np

from ctbot.study.run import MANIFEST, read_results, summarise

__all__ = ["write_report", "plot_settings", "SETTINGS"]

#: (column, axis label, bin edges or None for the column's own levels)
SETTINGS = [
    ("pixel_mm", "pixel size (mm)", None),
    ("slab_mm", "slab (mm)", None),
    ("tilt_deg", "gantry tilt (deg)", [0, 5, 10, 15, 20, 25.01]),
    ("dose", "dose (x default)", None),
    ("clutter", "clutter", None),
    ("height_frac", "cut height (fraction of rods)", [0, 0.1, 0.2, 0.35, 0.65, 0.8, 0.9, 1.0001]),
]
_CLUTTER_ORDER = {"none": 0, "some": 1, "heavy": 2}


def _groups(rows, col, edges):
    """[(x position, label, rows)] of the rows by a setting's level or bin."""
    if edges is None:
        keys = sorted({r[col] for r in rows}, key=lambda k: _CLUTTER_ORDER.get(k, k) if col == "clutter" else k)
        return [(k if col != "clutter" else _CLUTTER_ORDER.get(k, j), str(k), [r for r in rows if r[col] == k])
                for j, k in enumerate(keys)]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        g = [r for r in rows if r[col] is not None and math.isfinite(r[col]) and lo <= r[col] < hi]
        out.append(((lo + min(hi, edges[-1])) / 2, f"{lo:g}-{min(hi, edges[-1]):.3g}", g))
    return out


def plot_settings(rows: list[dict], path: Path, title: str = "", series: str = "chain") -> Path:
    """Success rate and TRE80 against each setting (one column per setting), PNG; one line
    per value of the rows' ``series`` key (the chain; a design, to compare studies)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chains = list(dict.fromkeys(r[series] for r in rows))
    fig, axes = plt.subplots(2, len(SETTINGS), figsize=(3.0 * len(SETTINGS), 5.6), sharey="row")
    for j, (col, label, edges) in enumerate(SETTINGS):
        for chain, mk in zip(chains, "os^Dvx<>"):
            g = _groups([r for r in rows if r[series] == chain], col, edges)
            g = [x for x in g if x[2]]
            if not g:
                continue
            xs = [x for x, _, _ in g]
            succ = [100 * np.mean([r["status"] == "ok" for r in rr]) for _, _, rr in g]
            axes[0, j].plot(xs, succ, marker=mk, label=f"{chain}")
            if len(chains) == 1:
                for x, _, rr in g:
                    axes[0, j].annotate(str(len(rr)), (x, 2), fontsize=6, ha="center", color="grey")
            med, p95, xo = [], [], []
            for x, _, rr in g:
                e = [r["err6_max_mm"] for r in rr if r["status"] == "ok" and math.isfinite(r["err6_max_mm"])]
                if e:
                    xo.append(x)
                    med.append(np.median(e))
                    p95.append(np.percentile(e, 95))
            if xo:
                line, = axes[1, j].plot(xo, med, marker=mk, label=f"{chain} median")
                axes[1, j].plot(xo, p95, marker=mk, ls="--", color=line.get_color(), label=f"{chain} p95")
        if col == "clutter":
            for ax in axes[:, j]:
                ax.set_xticks(list(_CLUTTER_ORDER.values()), list(_CLUTTER_ORDER))
        axes[1, j].set_xlabel(label)
        axes[0, j].set_ylim(0, 105)
        axes[0, j].grid(alpha=0.3)
        axes[1, j].grid(alpha=0.3)
    axes[0, 0].set_ylabel("registered ok (%)")
    axes[1, 0].set_ylabel("TRE at 80 mm, ok cases (mm, log)")
    if any(ln.get_xydata().size for ln in axes[1, 0].get_lines()):
        axes[1, 0].set_yscale("log")  # shared by the row; a rare gross error does not flatten the rest
    for ax in axes[:, 0]:
        if ax.get_legend_handles_labels()[0]:  # (no line: no case was accepted)
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _fmt(v, nd=3, pct=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.{nd}g}" if isinstance(v, float) else str(v)


def reasons(rows: list[dict], k: int = 8) -> dict[str, list[tuple[str, int]]]:
    """The most frequent reasons (first sentence, numbers as N) cases were not accepted, per chain."""
    out = {}
    for chain in sorted({r["chain"] for r in rows}):
        c = Counter(f"{r['status']}: " + re.sub(r"\d+(\.\d+)?", "N", (r["reason"] or "").split(". ")[0].split("(")[0])
                    .strip()[:110] for r in rows if r["chain"] == chain and r["status"] != "ok")
        out[chain] = c.most_common(k)
    return out


def write_report(out_dir, title: str | None = None) -> dict:
    """Write ``summary.json``, ``study.png`` and ``report.html`` in ``out_dir``; return the summary."""
    out_dir = Path(out_dir)
    rows = read_results(out_dir)
    man = json.loads((out_dir / MANIFEST).read_text())
    summ = summarise(rows)
    (out_dir / "summary.json").write_text(json.dumps({"design": man["design"], "seed": man["seed"],
                                                      "chain": man["chain"], "rows": len(rows), "by_chain": summ},
                                                     indent=1) + "\n")
    if not rows:
        return summ
    title = title or f"design study of {man['design']} (seed {man['seed']}, {len({r['case'] for r in rows})} cases)"
    png = plot_settings(rows, out_dir / "study.png", title)
    img = base64.b64encode(png.read_bytes()).decode()
    cols = [("cases", "cases", False), ("ok_share", "ok", True), ("failed_share", "failed", True),
            ("ambiguous_share", "ambiguous", True), ("error_share", "error", True),
            ("tre80_median_mm", "TRE80 median (mm)", False), ("tre80_p95_mm", "TRE80 p95 (mm)", False),
            ("tre80_max_mm", "TRE80 max (mm)", False), ("predicted_tre_median_mm", "predicted TRE median (mm)", False),
            ("in_bound95_share", "inside 95 % bound", True), ("silent_wrong", "ok with TRE80 &gt; 2 mm", False),
            ("slice_ms_median", "time per slice (ms)", False), ("register_ms_median", "registration (ms)", False)]
    head = "".join(f"<th>{c[1]}</th>" for c in cols)
    body = "".join("<tr><th>" + html.escape(ch) + "</th>" + "".join(f"<td>{_fmt(s[k], pct=p)}</td>" for k, _, p in cols)
                   + "</tr>" for ch, s in summ.items())
    why = "".join(f"<h3>{html.escape(ch)}: why cases were not accepted</h3><ul>"
                  + "".join(f"<li>{n} &times; {html.escape(t)}</li>" for t, n in lst) + "</ul>"
                  for ch, lst in reasons(rows).items() if lst)
    d = man.get("design_json", {})
    space = html.escape(json.dumps(man["space"]))
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:1em auto;color:#222}}
table{{border-collapse:collapse;font-size:13px}}td,th{{border:1px solid #bbb;padding:3px 6px;text-align:right}}
img{{max-width:100%}} code{{font-size:12px}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Design <b>{html.escape(man['design'])}</b> ({len(d.get('rods', []))} rods, digest <code>{man['design_digest']}</code>),
seed {man['seed']}, chain <b>{html.escape(man['chain'])}</b>, {len(rows)} rows. Each case: a random pose of the fiducial
cut by one slice, random scanner settings (sampled space: <code>{space}</code>), rendered by the image chain,
registered by ctbot, scored against the truth. TRE80: the largest error of the six points 80 mm from the
fiducial's centre (&plusmn;x, &plusmn;y, &plusmn;z); "inside 95 % bound": the error of a target 80 mm away in a random
direction inside the 95 % bound ctbot reports for it.</p>
<table><tr><th>chain</th>{head}</tr>{body}</table>
<h2>Success and error against each setting</h2>
<p>Top: share of cases registered <code>ok</code> (grey: cases in the bin). Bottom: TRE80 of the ok cases, median
(solid) and 95th percentile (dashed).</p>
<img alt="success rate and TRE against each setting" src="data:image/png;base64,{img}">
{why}
<p>Rows: <code>results.parquet/</code> (one Parquet file per chunk; <code>pyarrow.parquet.read_table</code> reads the
directory). Reproduce: <code>ctbot design study {html.escape(man['design'])} --cases
{len({r['case'] for r in rows})} --seed {man['seed']} --chain {html.escape(man['chain'])} --out DIR</code>.</p>
</body></html>
"""
    (out_dir / "report.html").write_text(page)
    return summ
