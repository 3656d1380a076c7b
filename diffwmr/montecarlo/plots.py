"""Figures of Monte Carlo studies: ``fan.png`` (paths and error envelopes, one row per gain
set) and ``metrics.png`` (histogram and CDF of every metric, the gain sets overlaid)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from diffwmr.files import save_figure
from diffwmr.montecarlo.stats import failure_indices, histogram
from diffwmr.montecarlo.study import METRICS, rollouts

LABELS = {
    "rms_error": "RMS position error [m]",
    "max_error": "largest position error [m]",
    "final_position_error": "final position error [m]",
    "final_heading_error": "final heading error [rad]",
    "late_max_error": "largest late position error [m]",
    "late_rms_error": "late RMS position error [m]",
    "settling_time": "settling time [s]",
    "saturation_time": "time in saturation [s]",
}


def plot_study(result, setup, spec, out_dir, gains=None, label="gains", study="study"):
    """``fan.png`` and ``metrics.png`` of one study (see :func:`plot_studies`)."""
    plot_studies({label: (result, gains)}, setup, spec, out_dir, study)


def plot_studies(runs, setup, spec, out_dir, study="study", n_paths=200, n_envelope=1000):
    """Write ``fan.png`` and ``metrics.png`` into ``out_dir`` for ``runs``:
    ``{label: (Result, gains)}`` of the same scenarios (one gain set, or two to compare).

    The fan shows each gain set's paths (failures in red, at most 30) and the percentile
    envelopes of its position error over the first ``n_envelope`` scenarios, re-simulated.
    The histograms and CDFs of every metric are counted in blocks
    (:func:`~diffwmr.montecarlo.stats.histogram`; the CDF in 1000 bins), in memory that does
    not grow with the number of scenarios.
    """
    from diffwmr.plot import _pyplot, reference_path

    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    out_dir = Path(out_dir)
    n_rows = len(runs)
    fig, axes = plt.subplots(n_rows, 2, figsize=(13, 4.6 * n_rows), squeeze=False)
    top = None
    for row, (label, (result, gains)) in enumerate(runs.items()):
        ax_xy, ax_e = axes[row]
        n_env = min(n_envelope, result.n_scenarios)
        failed, n_fail = failure_indices(result.success, 30)
        indices = np.concatenate([np.arange(n_env), failed])
        rollout, err = jax.device_get(rollouts(setup, spec, indices, gains, result.seed))
        t = np.asarray(rollout.t)[0]
        q, err = np.asarray(rollout.q), np.asarray(err)
        ok = result.success[indices]
        for i in np.flatnonzero(ok[:n_paths]):
            ax_xy.plot(q[i, :, 0], q[i, :, 1], color="C0", alpha=0.15, lw=0.7)
        shown = n_env + np.arange(failed.size)
        for i in shown:
            ax_xy.plot(q[i, :, 0], q[i, :, 1], color="C3", alpha=0.6, lw=0.9)
        ref_xy = reference_path(setup.reference, t)
        ax_xy.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1.2, label="nominal reference")
        ax_xy.plot([], [], color="C0", label="successful runs")
        ax_xy.plot([], [], color="C3", label=f"failed runs ({failed.size} of {n_fail} shown)")
        rate = 1 - n_fail / result.n_scenarios
        ax_xy.set(xlabel="x [m]", ylabel="y [m]", aspect="equal")
        ax_xy.set_title(f"{label}: paths ({rate:.1%} of {result.n_scenarios} succeed)")
        ax_xy.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        finite = np.where(np.isfinite(err[:n_env]), err[:n_env], np.nan)
        bands = np.nanpercentile(finite, [1, 5, 25, 50, 75, 95, 99], axis=0)
        for (lo, hi), alpha, name in (((0, 6), 0.15, "p1–p99"), ((1, 5), 0.25, "p5–p95")):
            ax_e.fill_between(t, bands[lo], bands[hi], color="C0", alpha=alpha, label=name)
        ax_e.fill_between(t, bands[2], bands[4], color="C0", alpha=0.4, label="p25–p75")
        ax_e.plot(t, bands[3], color="C0", lw=1.5, label="median")
        for i in shown:
            ax_e.plot(t, err[i], color="C3", alpha=0.5, lw=0.8)
        crit = result.criteria
        ax_e.axhline(crit.tolerance, color="k", ls=":", lw=1, label="success tolerance")
        ax_e.axvline(crit.settle_time, color="k", ls="-.", lw=1, label="settle time")
        ax_e.set(xlabel="t [s]", ylabel="position error [m]", yscale="log")
        ax_e.set_title(f"{label}: error envelopes (first {n_env} scenarios)")
        ax_e.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        if top is None:
            top = ax_e
        else:
            ax_e.sharey(top)
    fig.suptitle(f"{study}: {' vs '.join(runs)}")
    fig.tight_layout()
    save_figure(fig, out_dir / "fan.png")

    fig, axes = plt.subplots(2, len(METRICS), figsize=(3.3 * len(METRICS), 6.4))
    for j, name in enumerate(METRICS):
        for k, (label, (result, _)) in enumerate(runs.items()):
            counted = histogram(result.metrics[name], 50)
            if counted is None:  # no finite value
                continue
            color = f"C{k}"
            axes[0, j].stairs(*counted, fill=True, color=color, alpha=0.6, label=label)
            counts, edges = histogram(result.metrics[name], 1000)
            cdf = np.concatenate([[0.0], np.cumsum(counts) / counts.sum()])
            axes[1, j].plot(edges, cdf, color=color, label=label)
        axes[0, j].set_title(LABELS.get(name, name), fontsize=9)
        axes[1, j].set(xlabel=LABELS.get(name, name), ylim=(0, 1))
        axes[1, j].xaxis.label.set_size(8)
        for ax in axes[:, j]:
            ax.xaxis.set_major_locator(MaxNLocator(nbins=4))  # long tick labels do not overlap
    axes[0, 0].set_ylabel("scenarios")
    axes[1, 0].set_ylabel("fraction of scenarios ≤ x")
    # one legend under the panels: a run's label (a gains file's path) does not squeeze them
    legend = {}
    for ax in axes[0]:
        legend.update(zip(*reversed(ax.get_legend_handles_labels())))
    fig.legend(legend.values(), legend.keys(), loc="lower center", ncol=len(legend), fontsize=8)
    fig.suptitle(f"{study}: per-scenario metrics (finite values)")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    save_figure(fig, out_dir / "metrics.png")
