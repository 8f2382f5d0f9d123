"""Evaluation outputs: summary.json / summary.csv, details.npz, trajectories.png, table.png.

Every file is rendered first and written to a temporary name, and only then are all
renamed into place, so a failed or interrupted run never leaves half-written results,
nor a mix of an earlier run's files and its own.
"""

from __future__ import annotations

import csv
import io
import json
import math
import pathlib

import numpy as np

from dualguard import controllers
from dualguard.files import atomic_write_many, finite_or_none
from sim.evaluate import TABLE_FIELDS, EvalResult

REQUIRED_FILES = ("summary.json", "summary.csv", "details.npz", "trajectories.png", "table.png")

# What the paper reports for its hardware runs, where this project has it (the brief):
# DualGuard's planner time and its ratio to obstacle-penalty MPPI, at its K and H. The
# other cells of the paper's Table I are not transcribed here.
PAPER = {
    "samples": 1000,
    "horizon": 100,
    "dualguard": {"comp_time_ms": 2.5},
    "comp_time_ratio_dualguard_to_obs_penalty": 1.39,
    "note": "DualGuard MPPI (RA-L 2025) hardware runs, 1000 samples x 100 steps on an RTX 4060 laptop GPU; "
            "only these cells of its Table I are transcribed.",
}


def write_outputs(result: EvalResult, out_dir: pathlib.Path, provenance: dict) -> list[pathlib.Path]:
    """Writes every output file of ``result`` into ``out_dir`` (all or none); returns their paths."""
    out_dir = pathlib.Path(out_dir)
    summary = dict(result.summary, config=provenance)
    buf = io.BytesIO()
    np.savez_compressed(buf, **result.details, provenance=np.array(json.dumps(finite_or_none(provenance))))
    files = {
        "summary.json": (json.dumps(finite_or_none(summary), indent=2) + "\n").encode(),
        "summary.csv": summary_csv(result.summary).encode(),
        "details.npz": buf.getvalue(),
        "trajectories.png": trajectories_png(result),
        "table.png": table_png(result.summary),
    }
    return atomic_write_many({out_dir / name: data for name, data in files.items()}, parents=True)


def summary_csv(summary: dict) -> str:
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["controller", *TABLE_FIELDS])
    for name, row in summary["controllers"].items():
        writer.writerow([name] + ["" if isinstance(row[f], float) and not math.isfinite(row[f]) else row[f]
                                  for f in TABLE_FIELDS])
    return out.getvalue()


def table_text(summary: dict, samples: int, horizon: int) -> str:
    """The Table I columns; the paper's reported cells beside ours only where the run
    used the paper's ``samples`` (K) and ``horizon`` (H), as its timings depend on them."""
    paper_setting = (samples, horizon) == (PAPER["samples"], PAPER["horizon"])
    lines = []
    header = (f"{'controller':26s} {'fail':>9s} {'RelCost':>15s} {'CompTime ms':>12s} {'speed m/s':>9s} "
              f"{'lap s':>7s} {'laps':>5s} {'interv':>7s} {'min V':>7s} {'mismatch':>8s}"
              + (" | paper: CompTime" if paper_setting else ""))
    lines.append(header)
    lines.append("-" * len(header))
    for name, r in summary["controllers"].items():
        rel = "n/a" if not math.isfinite(r["rel_cost"]) else f"{r['rel_cost']:.3f}" + (
            f"±{r['rel_cost_se']:.3f}" if math.isfinite(r["rel_cost_se"]) else "")
        paper = PAPER.get(name, {}).get("comp_time_ms")
        paper_cell = f" | {'-' if paper is None else f'{paper:.1f}'}" if paper_setting else ""
        lines.append(
            f"{controllers.LABELS[name]:26s} {r['failures']:>3d}/{r['episodes']:<3d}{100 * r['failure_rate']:>3.0f}% "
            f"{rel:>15s} {r['comp_time_ms']:>12.2f} {_num(r['speed_mps'], 9, 2)} {_num(r['lap_time_s'], 7, 2)} "
            f"{r['laps']:>5.1f} {100 * r['interventions']:>6.1f}% {_num(r['min_value'], 7, 3)} "
            f"{_num(r['max_mismatch_mps'], 8, 3)}{paper_cell}")
    rows = summary["controllers"]
    if "dualguard" in rows and "obs_penalty" in rows:
        ratio = rows["dualguard"]["comp_time_ms"] / rows["obs_penalty"]["comp_time_ms"]
        lines.append(f"CompTime DualGuard / obstacle penalty: {ratio:.2f}x" + (
            f" (paper: {PAPER['comp_time_ratio_dualguard_to_obs_penalty']:.2f}x)" if paper_setting else ""))
    if summary.get("comp_time_devices", 1) > 1:
        lines.append(f"CompTime: each planner's samples split over {summary['comp_time_devices']} devices.")
    ref = summary["rel_cost_reference"]
    paired = ", ".join(f"{n} {row['rel_cost_episodes']}" for n, row in rows.items())
    lines.append(f"RelCost: cost normalised to {ref}, each controller over the episodes both it and {ref} "
                 f"completed ({paired}); "
                 f"mismatch: worst |MJX - kinematic| velocity (m/s) against the planner's "
                 f"{'/'.join(f'{b:g}' for b in summary['disturbance_bound_mps'])} m/s disturbance bound.")
    if paper_setting:
        lines.append(f"Paper: {PAPER['note']}")
    else:
        lines.append(f"Paper: its timings are for K={PAPER['samples']}, H={PAPER['horizon']}, not shown beside "
                     f"this run's K={samples}, H={horizon}.")
    return "\n".join(lines)


def _num(v: float, width: int, digits: int) -> str:
    return f"{'n/a':>{width}s}" if not math.isfinite(v) else f"{v:>{width}.{digits}f}"


def _figure_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def trajectories_png(result: EvalResult) -> bytes:
    """Every controller's first lap of episode 0 on the track, coloured by speed (as Fig. 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dualguard.track import plot_track

    names = list(result.summary["controllers"])
    cols = min(3, len(names))
    rows = int(math.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.0 * rows), squeeze=False)
    d = result.details
    length = result.setup.track.length
    for i, name in enumerate(names):
        ax = axes[i // cols][i % cols]
        plot_track(result.setup.track, ax=ax)
        states, active = d["states"][i, 0], d["active"][i, 0]
        lap_end = _first_lap_end(d, i, length)
        xy = states[:lap_end][active[:lap_end]]
        if len(xy):
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=xy[:, 3], s=3, cmap="viridis", vmin=0.6, vmax=1.45)
        reason = int(d["reason"][i, 0])
        from sim import events

        if reason in events.FAILURES:
            ax.plot(*d["event_xy"][i, 0], "rx", ms=12, mew=3)
        row = result.summary["controllers"][name]
        ax.set_title(f"{controllers.LABELS[name]}\nfailures {row['failures']}/{row['episodes']}, "
                     f"{row['speed_mps']:.2f} m/s", fontsize=9)
        ax.legend().remove() if ax.get_legend() else None
    for j in range(len(names), rows * cols):
        axes[j // cols][j % cols].axis("off")
    if names:
        fig.colorbar(sc, ax=axes, shrink=0.6, label="speed (m/s)")
    return _figure_bytes(fig)


def _first_lap_end(d, i, length) -> int:
    """How many records of episode 0 of controller ``i`` its first lap spans (all without
    one): record ``r`` is the state at ``(r + 1) dt``, so a lap of ``L`` seconds ends with
    record ``L / dt - 1``."""
    lap_times = d["lap_times"][i, 0]
    if np.isfinite(lap_times[0]):
        return int(round(lap_times[0] / float(d["dt"])))
    return d["states"].shape[2]


def table_png(summary: dict) -> bytes:
    """Bar charts of the table's main columns, as PNG bytes."""
    return _figure_bytes(table_figure(summary))


def table_figure(summary: dict):
    """The figure of :func:`table_png`: one bar chart per column, a controller without a
    value (no lap, no episode to compare) marked n/a instead of a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["controllers"])
    labels = [controllers.LABELS[n].replace(" MPPI", "\nMPPI").replace(" + ", "\n+ ") for n in names]
    columns = [("failure_rate", "failure rate"), ("rel_cost", "relative cost"), ("comp_time_ms", "planner ms / step"),
               ("speed_mps", "mean speed (m/s)"), ("lap_time_s", "lap time (s)"), ("interventions", "interventions")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    for ax, (key, title) in zip(axes.ravel(), columns):
        vals = [summary["controllers"][n][key] for n in names]
        known = [v is not None and math.isfinite(v) for v in vals]
        # A missing value (no lap completed, no episode to compare) is no bar of zero height.
        ax.bar([i for i, k in enumerate(known) if k], [v for v, k in zip(vals, known) if k],
               color=["#1f77b4" if n != "dualguard" else "#d62728" for n, k in zip(names, known) if k])
        for i in (i for i, k in enumerate(known) if not k):
            ax.text(i, 0.0, "n/a", ha="center", va="bottom", fontsize=8, color="0.4")
        ax.set_xticks(range(len(names)), labels, fontsize=7)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_title(title)
    fig.tight_layout()
    return fig
