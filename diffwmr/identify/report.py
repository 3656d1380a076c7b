"""What ``diffwmr identify`` keeps of a fit (:class:`~diffwmr.identify.fitting.Fit`):
``model.json`` (:func:`diffwmr.identified.save_model`), ``fit.png`` (logged vs fitted paths
and the residuals) and the printed table."""

from __future__ import annotations

import os

import numpy as np

from diffwmr import identified
from diffwmr._math import wrap_angle
from diffwmr.files import save_figure


def write(fit, logs, out):
    """Write ``out/model.json`` and ``out/fit.png`` of a fit (:class:`.fitting.Fit`)."""
    os.makedirs(out, exist_ok=True)
    entries = [
        {
            "name": log.name,
            "samples": len(log.t),
            "duration": float(log.t[-1] - log.t[0]),
            "q0": np.asarray(fit.q0[i]).tolist(),
            "q0_std": np.asarray(fit.q0_std[i]).tolist(),
            "rms_position": rms[0],
            "rms_heading": rms[1],
        }
        for i, (log, rms) in enumerate(zip(logs, fit.rms_per_log))
    ]
    identified.save_model(
        os.path.join(out, "model.json"),
        fit.model,
        fit.params,
        fit.std,
        fit.nominal,
        fit.free,
        fit.rms_position,
        fit.rms_heading,
        entries,
        noise_std={"position": fit.sigma[0], "heading": fit.sigma[1]},
        delay_cost={str(k): v for k, v in fit.delay_cost.items()},
        **quality(fit),
        **getattr(fit, "extra", {}),  # delay_s, windows, explained_motion, wheel_speed_max
    )
    plot(fit, logs, os.path.join(out, "fit.png"))


def quality(fit):
    """model.json's entries on the fit's quality: the lag model, both σ, the residual tests,
    the noise the logs show, the warnings and failures (:class:`.fitting.Fit`)."""
    return {
        "lag": fit.lag,
        "std_laplace": fit.std_laplace,
        "std_hac": fit.std_hac,
        "hac_bandwidth": fit.hac_bandwidth,
        "residual_tests": fit.tests,
        "log_noise_std": {"position": fit.log_noise[0], "heading": fit.log_noise[1]},
        "warnings": list(fit.warnings),
        "failures": list(fit.failures),
    }


def plot(fit, logs, path):
    """Logged vs fitted paths (one panel per log) and the residuals over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(logs)
    fig = plt.figure(figsize=(4.2 * max(n, 2), 7.6), layout="constrained")
    grid = fig.add_gridspec(2, max(n, 2) * 2)
    width = max(n, 2) * 2 // n
    for i, log in enumerate(logs):
        ax = fig.add_subplot(grid[0, i * width : (i + 1) * width])
        k = len(log.t)
        ax.plot(log.q[:, 0], log.q[:, 1], "-", lw=4, color="0.75", label="logged")
        ax.plot(*fit.predicted[i, :k, :2].T, "--", lw=1.0, color="C3", label="fitted")
        ax.set(title=log.name, xlabel="x (m)", ylabel="y (m)", aspect="equal")
        ax.margins(0.08)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside upper right", ncols=2)
    half = max(n, 2)
    ax_p = fig.add_subplot(grid[1, :half])
    ax_h = fig.add_subplot(grid[1, half:])
    for i, log in enumerate(logs):
        k = len(log.t)
        e = fit.predicted[i, :k] - log.q
        ax_p.plot(log.t, 1e3 * np.hypot(e[:, 0], e[:, 1]), lw=0.8, label=log.name)
        ax_h.plot(log.t, 1e3 * np.asarray(wrap_angle(e[:, 2])), lw=0.8)
    ax_p.set(title="position residual", xlabel="t (s)", ylabel="|fitted − logged| (mm)")
    ax_h.set(title="heading residual", xlabel="t (s)", ylabel="fitted − logged (mrad)")
    ax_p.legend(loc="upper left", bbox_to_anchor=(0.0, -0.18), ncols=n, frameon=False)
    save_figure(fig, path)


def format_table(fit, truth=None, umbmark=None):
    """Parameter | (truth) | estimate ± σ | (UMBmark) table, as text."""
    cols = ["parameter"] + (["truth"] if truth else []) + ["estimate ± σ"]
    cols += ["UMBmark"] if umbmark else []
    rows = []
    for name, value in fit.params.items():
        sd = fit.std.get(name)
        est = f"{value:.6g}" if sd is None else f"{value:.6g} ± {sd:.2g}"
        if name == "delay":
            est += " samples"
        if name not in fit.std:
            est += " (fixed)"
        row = [name] + ([f"{truth[name]:.6g}"] if truth else []) + [est]
        if umbmark:
            row.append(f"{umbmark[name]:.6g}" if name in umbmark else "—")
        rows.append(row)
    widths = [max(len(r[i]) for r in [cols] + rows) for i in range(len(cols))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))
    out = [line(cols), line(["-" * w for w in widths])] + [line(r) for r in rows]
    extra = getattr(fit, "extra", {})
    if extra.get("delay_s") is not None:
        sd = extra.get("delay_s_std")
        out.append(
            f"delay {1e3 * extra['delay_s']:.4g}"
            + ("" if sd is None else f" ± {1e3 * sd:.2g}")
            + f" ms (samples of {1e3 * extra['sample_time']:.4g} ms); "
            + f"{len(extra['windows'])} windows"
        )
    out.append(
        f"rms position {1e3 * fit.rms_position:.3g} mm, rms heading "
        f"{1e3 * fit.rms_heading:.3g} mrad"
    )
    return "\n".join(out)
