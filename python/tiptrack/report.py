"""The Monte Carlo report: ``DIR/index.html`` with PNG plots (matplotlib, Agg backend).

>>> r = tiptrack._tiptrack.montecarlo("or-hard", 10, 1, workers=2, details=True)
>>> write_report(r, Path("out"))      # -> out/index.html, out/*.png

Plots: tip error against time for the first run with the occlusion, metal (EM distortion) and
deflection intervals of its recording shaded; histograms of every scored error; ANEES against
time with its 95 % band; the 3-D path (truth and each method) of the first run.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

# Shaded intervals: event key in the recording header -> (label, colour).
EVENTS = {"occlusions_ns": ("optical occlusion", "0.55"), "metal_ns": ("metal (EM distortion)", "tab:purple"),
          "deflections_ns": ("tip deflection", "tab:orange")}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax: Any, events: dict[str, list[list[int]]]) -> None:
    for key, (label, colour) in EVENTS.items():
        for k, (a, b) in enumerate(events.get(key, [])):
            ax.axvspan(a * 1e-9, b * 1e-9, color=colour, alpha=0.18, lw=0, label=label if k == 0 else None)


def plot_error_vs_time(r: dict[str, Any], path: Path) -> None:
    plt = _plt()
    first = r["first"]
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    _shade(ax, first["events"])
    for name, t in first["tracks"].items():
        ax.plot(t["err_t_ns"] * 1e-9, t["err_mm"], lw=0.9, label=name)
    ax.set_yscale("log")
    ax.set_xlabel("time (s, reference clock)")
    ax.set_ylabel("tip error (mm)")
    ax.set_title(f"{r['scenario']}: tip error, run seed {first['seed']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(ncol=6, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_histograms(r: dict[str, Any], path: Path) -> None:
    plt = _plt()
    det = r["details"]
    errors = [np.asarray(d["errors_mm"]) for d in det.values()]
    lo = max(min(float(e[e > 0].min()) for e in errors if np.any(e > 0)), 1e-3)
    hi = max(float(e.max()) for e in errors)
    bins = np.geomspace(lo, hi, 60)
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    for name, e in zip(det, errors):
        ax.hist(e, bins=bins, histtype="step", lw=1.2, density=True, label=f"{name} (RMSE {r['methods'][name]['tip_rmse_mm']:.2f})")
    ax.set_xscale("log")
    ax.set_xlabel("tip error (mm)")
    ax.set_ylabel("density")
    ax.set_title(f"{r['scenario']}: tip error over {r['runs']} runs, every scored output time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_anees(r: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    lo, hi = next(iter(r["methods"].values()))["anees_band"]
    ax.axhspan(lo, hi, color="tab:green", alpha=0.2, lw=0, label=f"95% band for {r['runs']} runs [{lo:.2f}, {hi:.2f}]")
    if "first" in r:
        _shade(ax, r["first"]["events"])
    for name, d in r["details"].items():
        ax.plot(np.asarray(d["anees_t_ns"]) * 1e-9, d["anees"], lw=0.8, label=f"{name} (mean {r['methods'][name]['anees']:.2f})")
    ax.set_yscale("log")
    ax.set_xlabel("time (s, reference clock)")
    ax.set_ylabel("position ANEES (3 dof)")
    ax.set_title(f"{r['scenario']}: ANEES over {r['runs']} runs (shading: events of the first run)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(ncol=2, fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_path(r: dict[str, Any], path: Path) -> None:
    plt = _plt()
    first = r["first"]
    fig = plt.figure(figsize=(8, 7), dpi=100)
    ax = fig.add_subplot(projection="3d")
    truth = first["truth_tip_mm"]
    ax.plot(truth[:, 0], truth[:, 1], truth[:, 2], color="k", lw=1.6, label="truth")
    for name, t in first["tracks"].items():
        x = t["tip_mm"]
        ax.plot(x[:, 0], x[:, 1], x[:, 2], lw=0.7, alpha=0.8, label=name)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{r['scenario']}: tip path in Reference, run seed {first['seed']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _batch_cells(m: dict[str, Any]) -> str:
    """Batch-means NEES test cells: mean, band, verdict (empty where the series is too short)."""
    if m.get("nees_batch") is None:
        return "<td></td><td></td><td>too short</td>"
    a, b = m["nees_batch_band"]
    return f"<td>{m['nees_batch']:.2f}</td><td>[{a:.2f}, {b:.2f}]</td><td>{'yes' if m['nees_consistent'] else 'no'}</td>"


def _table(r: dict[str, Any]) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{m['tip_rmse_mm']:.3f}</td><td>{m['tip_p95_mm']:.3f}</td><td>{m['tip_max_mm']:.3f}</td>"
        f"<td>{m['anees']:.2f}</td><td>[{m['anees_band'][0]:.2f}, {m['anees_band'][1]:.2f}]</td>{_batch_cells(m)}</tr>"
        for n, m in r["methods"].items()
    )
    if r.get("pcrlb_rmse_mm") is not None:
        rows += f"<tr><td>PCRLB</td><td>{r['pcrlb_rmse_mm']:.3f}</td>" + "<td></td>" * 8 + "</tr>"
    return ("<table><tr><th>method</th><th>RMSE (mm)</th><th>p95 (mm)</th><th>max (mm)</th><th>ANEES</th><th>95% band</th>"
            "<th>NEES batch means</th><th>batch 95% band</th><th>consistent</th></tr>"
            f"{rows}</table>")


def write_report(r: dict[str, Any], out: Path) -> Path:
    """Writes ``out/index.html`` and its PNGs from a ``montecarlo(..., details=True)`` result."""
    if "details" not in r or "first" not in r:
        raise ValueError("write_report needs a Monte Carlo result computed with details=True")
    out.mkdir(parents=True, exist_ok=True)
    plots = [("error_vs_time.png", "Tip error against time (first run), events shaded", plot_error_vs_time),
             ("error_histogram.png", "Tip error histograms (all runs)", plot_histograms),
             ("anees.png", "ANEES against time with its 95% band", plot_anees),
             ("path3d.png", "3-D tip path (first run)", plot_path)]
    for name, _, fn in plots:
        fn(r, out / name)
    figs = "".join(f"<h2>{html.escape(title)}</h2><img src='{name}' alt='{html.escape(title)}'>" for name, title, _ in plots)
    page = (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>tiptrack: {html.escape(r['scenario'])}</title>"
        "<style>body{font-family:sans-serif;max-width:1150px;margin:2em auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 9px;text-align:right}td:first-child{text-align:left}img{max-width:100%}</style>"
        "</head><body>"
        f"<h1>tiptrack Monte Carlo: {html.escape(r['scenario'])}</h1>"
        f"<p>{r['runs']} runs from seed {r['seed']}. Tip error over every run and output time after 1 s (reference clock, 50 Hz); "
        "position ANEES = time average of the per-time average NEES over runs, with its 95% χ² band.</p>"
        f"{_table(r)}{figs}</body></html>"
    )
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
