"""The leaderboard's table (``leaderboard.md``) and figures: ``robustness.png`` (success
rate and p95 largest error along each stress axis, book vs tuned, all laws) and
``paths.png`` (each law's worst stress scenario, book vs tuned gains)."""

from __future__ import annotations

import math

import numpy as np

from diffwmr import montecarlo
from diffwmr.files import save_figure
from diffwmr.plot import reference_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _num(x, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "∞" if x is not None else "–"
    return f"{x:.{digits}g}"


def _gains(gains):
    parts = []
    for k, v in gains.items():
        v = np.asarray(v, float)
        if v.size > 4:
            parts.append(f"{k}: {v.size} entries")
            continue
        text = _num(float(v)) if v.ndim == 0 else "[" + ", ".join(_num(float(x)) for x in v) + "]"
        parts.append(f"{k} = {text}")
    return "; ".join(parts)


def _interval(m, key):
    lo, hi = m[f"{key}_ci"]
    return f"{_num(m[f'{key}_m'])} [{_num(lo)}, {_num(hi)}]"


def _mean(m):
    lo, hi = m["ci"]
    return f"{_num(m['mean'])} ± {_num((hi - lo) / 2 if hi is not None else None, 2)}"


def table(board):
    """The Markdown table of the leaderboard: one line per law and gain set, the late error
    (what success judges) as the headline error."""
    c = board["criteria"]
    lines = [
        "| law | gains | free: values | success [95 % CI] | p95 late error [m] [CI] "
        "| p99 late error [m] | RMS late error [m] | diverged | reversed | selected |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in board["rows"]:
        for who in ("book", "tuned"):
            m = row[who]
            lines.append(
                f"| {row['law'] if who == 'book' else ''} | {who} | {_gains(m['gains'])} "
                f"| {montecarlo.format_success(m)} | {_interval(m, 'p95_late_error')} "
                f"| {_num(m['p99_late_error_m'])} | {_mean(m['rms_late_error_m'])} "
                f"| {m['n_diverged']} of {m['n_scenarios']} | {m['n_reversed']} "
                f"| {row['selected'] if who == 'tuned' else ''} |"
            )
    lines += [
        "",
        f"Success: within {c['tolerance']} m and {c['heading_tolerance']} rad of the reference "
        f"from {c['settle_time']} s on; diverged: ever {c['bound']} m further off than at the "
        "start. Late error: the "
        "largest position error from the settle time on. Intervals: 95 % (Wilson for rates, "
        "order statistics for percentiles, normal for means: ± half-width).",
        "",
        "| law | Δ success (tuned − book) [CI] | p95 late error tuned/book | Δ RMS late error "
        "[m] [CI] | regressions |",
        "|---|---|---|---|---|",
    ]
    for row in board["rows"]:
        d = row["improvement"]
        s, r = d["success_rate"], d["rms_late_error_m"]
        verdict = " (better)" if d.get("p95_late_error_better") else (
            " (worse)" if d.get("p95_late_error_worse") else "")
        lines.append(
            f"| {row['law']} | {_pct(s['mean'])} [{_pct(s['ci'][0])}, {_pct(s['ci'][1])}] "
            f"| {_num(d['p95_late_error_ratio'])}{verdict} | {_num(r['mean'])} "
            f"[{_num(r['ci'][0])}, {_num(r['ci'][1])}] | {'; '.join(d['regressions']) or 'none'} |"
        )
    if board.get("missing"):
        names = ", ".join(law.get("controller", law["example"]) for law in board["missing"])
        lines += ["", f"Not run in this directory (rows missing): {names}."]
    return "\n".join(lines) + "\n"


def _pct(x):
    return "–" if x is None else f"{x:+.2%}"


def robustness(path, rows):
    """One column per stress axis: success rate (top) and p95 late position error
    (bottom) vs the axis, one colour per law, book gains dashed, tuned solid."""
    plt = _pyplot()
    from .config import AXES

    swept = [(i, row) for i, row in enumerate(rows) if row["sweeps"] is not None]
    axes_ = list(AXES)

    fig, grid = plt.subplots(2, len(axes_), figsize=(4.2 * len(axes_), 8.2), squeeze=False)
    for j, axis in enumerate(axes_):
        top, bottom = grid[0, j], grid[1, j]
        for i, row in swept:
            s = row["sweeps"][axis]
            for who, style in (("book", "--"), ("tuned", "-")):
                label = f"{row['law']}, {who}"
                top.plot(s["values"], s[who]["success_rate"], style, marker="o", ms=3,
                         color=f"C{i}", label=label)
                p95 = np.asarray(s[who]["p95_late_error_m"], float)
                bottom.plot(s["values"], np.where(np.isfinite(p95), p95, np.nan), style,
                            marker="o", ms=3, color=f"C{i}")
        top.set(ylabel="success rate", ylim=(-0.03, 1.03), title=AXES[axis])
        bottom.set(xlabel=AXES[axis], ylabel="p95 late position error [m]", yscale="log")
        for ax in (top, bottom):
            ax.grid(alpha=0.3, which="both")
    handles, labels = grid[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8,
               title="law, gains (book: dashed, tuned: solid); diverged runs count as "
               "infinitely far (off the p95 plot)", title_fontsize=8)
    fig.tight_layout(rect=(0, 0.06 + 0.022 * math.ceil(len(labels) / 4), 1, 1))
    save_figure(fig, path)


def paths(path, rows, replays, seed, settle_time):
    """One panel per law: the reference and, for each gain set, its worst stress scenario
    (largest position error from ``settle_time`` s on, the late error) driven by those gains."""
    plt = _pyplot()
    n = len(rows)
    cols = min(n, 4)
    nrows = math.ceil(n / cols)
    fig, grid = plt.subplots(nrows, cols, figsize=(4.3 * cols, 4.3 * nrows + 0.6), squeeze=False)
    for ax, row, (setup, spec, gains, worst) in zip(grid.flat, rows, replays):
        t = np.arange(setup.steps + 1) * setup.dt
        ref = reference_path(setup.reference, t)
        ax.plot(ref[:, 0], ref[:, 1], color="0.6", lw=2.5, alpha=0.6, label="reference")
        for who, style, color in (("book", "--", "C3"), ("tuned", "-", "C0")):
            rollout, err = montecarlo.rollouts(setup, spec, np.asarray(worst[who]), gains[who],
                                               seed)
            for j, i in enumerate(worst[who]):
                q = np.asarray(rollout.q[j])
                e = float(np.nanmax(np.asarray(err[j])[t >= settle_time - 1e-9 * setup.dt]))
                ax.plot(q[:, 0], q[:, 1], style, color=color, lw=1.2,
                        label=f"{who}: scenario {i}, late error {_num(e)} m")
                ax.plot(q[0, 0], q[0, 1], "o", color=color, ms=4)
        ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title=row["law"])
        pad = 0.6
        ax.set_xlim(ref[:, 0].min() - pad, ref[:, 0].max() + pad)
        ax.set_ylim(ref[:, 1].min() - 2 * pad, ref[:, 1].max() + pad)  # room for the legend
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower center", framealpha=0.9)
    for ax in list(grid.flat)[n:]:
        ax.axis("off")
    fig.suptitle("Worst stress scenario of each gain set (largest late error; dots: starts)",
                 fontsize=11)
    fig.tight_layout()
    save_figure(fig, path)
