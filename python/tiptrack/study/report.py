"""The sweep report: ``DIR/index.html`` with one PNG per (metric, varied key): the metric's mean
over seeds against the key, one line per method, with its 95 % confidence band (Student t over
seeds). With more than one key varied, one panel per combination of the other keys' values.
"""

from __future__ import annotations

import html
import itertools
from pathlib import Path
from typing import Any, Sequence

from tiptrack.report import _plt
from tiptrack.study.grid import Axis

# Metric → axis label; the ones a study reads first.
PLOTTED = {"tip_rmse_mm": "tip RMSE (mm)", "tip_p95_mm": "tip error p95 (mm)",
           "tip_rmse_occluded_mm": "tip RMSE while occluded (mm)", "anees": "position ANEES"}


def _numeric(axis: Axis) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in axis.values)


def plot_metric(summary: Sequence[dict[str, Any]], axes: Sequence[Axis], key: str, metric: str, path: Path, title: str) -> bool:
    """One figure; False (nothing written) when the metric is null everywhere."""
    if all(s[metric] is None for s in summary):
        return False
    plt = _plt()
    axis = next(a for a in axes if a.key == key)
    others = [a for a in axes if a.key != key and len(a.values) > 1]
    panels = list(itertools.product(*(a.values for a in others))) or [()]
    fig, axs = plt.subplots(1, len(panels), figsize=(4.6 * len(panels) + 1.5, 4.2), dpi=100, squeeze=False, sharey=True)
    methods = list(dict.fromkeys(s["method"] for s in summary))
    xs = list(axis.values) if _numeric(axis) else list(range(len(axis.values)))
    for ax, combo in zip(axs[0], panels):
        fixed = dict(zip((a.key for a in others), combo))
        for i, m in enumerate(methods):
            pts = [next((s for s in summary if s["method"] == m and s[key] == v and all(s[k] == fv for k, fv in fixed.items())), None) for v in axis.values]
            ys = [p[metric] if p and p[metric] is not None else float("nan") for p in pts]
            lo = [p[f"{metric}_lo"] if p and p[f"{metric}_lo"] is not None else float("nan") for p in pts]
            hi = [p[f"{metric}_hi"] if p and p[f"{metric}_hi"] is not None else float("nan") for p in pts]
            colour = f"C{i % 10}"
            ax.plot(xs, ys, marker="o", ms=3, lw=1.2, color=colour, label=m)
            ax.fill_between(xs, lo, hi, color=colour, alpha=0.15, lw=0)
        if not _numeric(axis):
            ax.set_xticks(xs, [str(v) for v in axis.values])
        ax.set_xlabel(key)
        ax.set_title(", ".join(f"{k} = {v}" for k, v in fixed.items()) or title, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        # Errors and NEES span decades across methods; a consistent ANEES is the 3 of 3 DoF.
        ax.set_yscale("log")
        if metric == "anees":
            ax.axhline(3.0, color="k", ls="--", lw=0.8)
    axs[0][0].set_ylabel(PLOTTED.get(metric, metric))
    axs[0][-1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))
    if others:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def write_report(summary: Sequence[dict[str, Any]], axes: Sequence[Axis], out: Path, scenario: str, seeds: Sequence[int], elapsed_s: float) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    varied = [a for a in axes if len(a.values) > 1] or list(axes)
    title = f"{scenario}: mean over {len(seeds)} seeds, 95 % band"
    figures = []
    for a in varied:
        for metric in PLOTTED:
            name = f"{metric}_vs_{a.key.replace('.', '_')}.png"
            if plot_metric(summary, axes, a.key, metric, out / name, title):
                figures.append(name)
    keys = [a.key for a in axes]
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = []
    for s in summary:
        cells = "".join(f"<td>{html.escape(str(s[k]))}</td>" for k in keys)
        def num(m: str) -> str:
            if s[m] is None:
                return "<td>-</td>"
            band = f" [{s[m + '_lo']:.3f}, {s[m + '_hi']:.3f}]" if s[m + "_lo"] is not None else ""
            return f"<td>{s[m]:.3f}{band}</td>"
        share = "-" if s["consistent_share"] is None else f"{100 * s['consistent_share']:.0f} %"
        body.append(f"<tr>{cells}<td>{html.escape(s['method'])}</td><td>{s['seeds']}</td>{num('tip_rmse_mm')}{num('tip_p95_mm')}"
                    f"{num('tip_rmse_occluded_mm')}{num('anees')}<td>{share}</td></tr>")
    imgs = "\n".join(f'<p><img src="{f}" alt="{html.escape(f)}"></p>' for f in figures)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>tiptrack sweep: {html.escape(scenario)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}} img{{max-width:100%}}</style></head><body>
<h1>tiptrack sweep: {html.escape(scenario)}</h1>
<p>{len(summary)} (point, method) cells, seeds {seeds[0]}&ndash;{seeds[-1]} ({len(seeds)} per point); checks and runs took {elapsed_s:.1f} s.
Each figure: the mean over seeds, its 95 % confidence band (Student t) shaded. Rows of every run:
<a href="results.csv">results.csv</a>, <a href="results.parquet">results.parquet</a>.</p>
{imgs}
<h2>Per point and method: mean over seeds [95 % band]</h2>
<table><tr>{head}<th>method</th><th>seeds</th><th>tip RMSE (mm)</th><th>p95 (mm)</th><th>RMSE occluded (mm)</th><th>ANEES</th><th>batch test consistent</th></tr>
{chr(10).join(body)}
</table></body></html>
"""
    (out / "index.html").write_text(page)
    return out / "index.html"
