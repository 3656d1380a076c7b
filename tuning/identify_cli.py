"""What ``diffwmr identify`` writes and prints of a fit (``model.json``, ``fit.png``, the
table), and its demo: :func:`demo` simulates its own logs (a UMBmark square both ways and a
figure eight) from a known truth and compares the fit with UMBmark's closed-form correction
(Borenstein & Feng 1996)."""

from __future__ import annotations

import io
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffwmr as dw
from diffwmr import actuators, identified, references
from diffwmr._deprecated import moved
from diffwmr._math import wrap_angle
from diffwmr.book import example
from diffwmr.controllers import make
from diffwmr.controllers.path import LineSegmentsGains
from diffwmr.files import save_figure, write_atomic, write_npz
from diffwmr.models import DiffDrive

from . import identify

SQUARE = 4.0  # UMBmark's square side (m)
DT = 0.05  # demo sample time (s)
TRUTH_SUBSTEPS = 10
NOISE = (1e-3, 1e-3, 2e-3)  # demo pose noise σ (m, m, rad)
DEMO_TRUTH = {"r_right": 0.0303, "r_left": 0.03015, "L": 0.206, "tau": 0.08, "delay": 2}
"""The demo's robot: right wheel +1 %, left +0.5 %, track +3 % of ``DiffDrive()``, 80 ms
lag, two steps (0.1 s) of delay."""


def write(fit, logs, out):
    """Write ``out/model.json`` and ``out/fit.png`` of a :class:`~tuning.identify.Fit`."""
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
    )
    plot(fit, logs, os.path.join(out, "fit.png"))


def quality(fit):
    """model.json's entries on the fit's quality: the lag model, both σ, the residual tests,
    the noise the logs show, the warnings and failures (:class:`~tuning.identify.Fit`)."""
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
        est = (
            f"{value:.6g}"
            if name not in fit.std
            else (f"{value:d} (searched)" if sd is None else f"{value:.6g} ± {sd:.2g}")
        )
        if name not in fit.std:
            est += " (fixed)"
        row = [name] + ([f"{truth[name]:.6g}"] if truth else []) + [est]
        if umbmark:
            row.append(f"{umbmark[name]:.6g}" if name in umbmark else "—")
        rows.append(row)
    widths = [max(len(r[i]) for r in [cols] + rows) for i in range(len(cols))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))
    out = [line(cols), line(["-" * w for w in widths])] + [line(r) for r in rows]
    out.append(
        f"rms position {1e3 * fit.rms_position:.3g} mm, rms heading "
        f"{1e3 * fit.rms_heading:.3g} mrad"
    )
    return "\n".join(out)


def umbmark(end_cw, end_ccw, nominal, side=SQUARE):
    """UMBmark's correction from the end errors ``(ε_x, ε_y)`` (m) of one clockwise and one
    counter-clockwise square of ``side`` (m), both starting along +x: type A (track width,
    ``α``) and type B (wheel diameters, ``β``) errors,
    ``α = (ε_cw + ε_ccw)/(−4 side)``, ``β = (ε_cw − ε_ccw)/(−4 side)`` (x errors, rad),
    ``E_b = (π/2)/(π/2 − α)``, ``R = (side/2)/sin(β/2)``, ``E_d = (R + L/2)/(R − L/2)``.
    Returns the corrected ``{"L", "r_right", "r_left"}`` (mean radius kept nominal)."""
    alpha = (end_cw[0] + end_ccw[0]) / (-4.0 * side)
    beta = (end_cw[0] - end_ccw[0]) / (-4.0 * side)
    e_b = (math.pi / 2) / (math.pi / 2 - alpha)
    if abs(beta) < 1e-12:
        e_d = 1.0
    else:
        radius = (side / 2) / math.sin(beta / 2)
        e_d = (radius + nominal.L / 2) / (radius - nominal.L / 2)
    return {
        "L": e_b * nominal.L,
        "r_right": 2 * nominal.r / (1 / e_d + 1),
        "r_left": 2 * nominal.r / (e_d + 1),
        "E_d": e_d,
        "E_b": e_b,
    }


def _square(clockwise):
    s = -SQUARE if clockwise else SQUARE
    return ((0.0, 0.0), (SQUARE, 0.0), (SQUARE, s), (0.0, s), (0.0, 0.0))


def _commands(nominal, setup_like):
    """The commands (n, 2) the robot's own loop sends (the law on its nominal model, as on
    odometry), cut where the run ends."""
    controller, gains, q0, reference, steps = setup_like
    run = dw.simulate(
        nominal, controller, gains, jnp.asarray(q0), reference, dt=DT, steps=steps, integrator="rk4"
    )
    return np.asarray(run.q), np.asarray(run.u)


def demo_logs(out, seed=0):
    """Simulate the demo's logs into ``out/logs``: squares (CSV, ``v, omega``) and a figure
    eight (NPZ, wheel rates); returns their paths and the squares' UMBmark end errors."""
    nominal = DiffDrive()
    model, act = identified.plant("diff_drive", DEMO_TRUTH, nominal)
    act = actuators.resolve(act)
    law = make("line_segments")
    gains = LineSegmentsGains(K1=5.0, K2=3.0, V0=0.3)
    eight = example("3.9")
    runs = {
        "square_cw.csv": (law, gains, (0.0, 0.0, 0.0), references.Waypoints(_square(True)), 1300),
        "square_ccw.csv": (law, gains, (0.0, 0.0, 0.0), references.Waypoints(_square(False)), 1300),
        "figure_eight.npz": (eight.controller, eight.gains, eight.q0, eight.reference, 600),
    }
    if os.path.islink(os.path.join(out, "logs")):
        raise ValueError(f"{os.path.join(out, 'logs')} is a link; the demo writes its logs there")
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    key = jax.random.key(seed)
    paths, ends = [], {}
    for i, (name, run) in enumerate(runs.items()):
        believed, u = _commands(nominal, run)
        if name.startswith("square"):  # stop at the return to the start (odometry's view)
            k = len(u) // 2 + int(np.argmin(np.hypot(*believed[len(u) // 2 :, :2].T)))
            believed, u = believed[: k + 1], u[:k]
        u = np.concatenate([u, np.zeros((1, 2))])
        t = DT * np.arange(len(u))
        q = identify.replay(
            model,
            act,
            jnp.asarray(run[2], float),
            jnp.asarray(u[:-1]),
            jnp.full(len(u) - 1, DT),
            TRUTH_SUBSTEPS,
        )
        q = np.asarray(q) + np.asarray(NOISE) * np.asarray(
            jax.random.normal(jax.random.fold_in(key, i), q.shape)
        )
        path = os.path.join(out, "logs", name)
        cols = {"t": t, "x": q[:, 0], "y": q[:, 1], "phi": q[:, 2]}
        if name.endswith(".npz"):
            w_right, w_left = nominal.wheel_rates(u[:, 0], u[:, 1])
            write_npz(path, **cols, wheel_right=w_right, wheel_left=w_left)
        else:
            cols.update(v=u[:, 0], omega=u[:, 1])
            text = io.StringIO()
            np.savetxt(
                text,
                np.stack(list(cols.values()), 1),
                delimiter=",",
                header=",".join(cols),
                comments="",
            )
            write_atomic(path, text.getvalue())
            ends[name] = q[-1, :2] - believed[-1, :2]
        paths.append(path)
    return paths, ends


def demo(out, seed=0):
    """Simulate logs from the truth :data:`DEMO_TRUTH`, fit them, write the results and
    print truth vs estimate ± σ beside UMBmark's correction; returns the fit."""
    start = time.perf_counter()
    paths, ends = demo_logs(out, seed)
    logs = [identify.read_log(p) for p in paths]
    fit = identify.fit(logs)
    correction = umbmark(ends["square_cw.csv"], ends["square_ccw.csv"], DiffDrive())
    write(fit, logs, out)
    print(format_table(fit, DEMO_TRUTH, correction))
    e_d = DEMO_TRUTH["r_right"] / DEMO_TRUTH["r_left"]
    e_b = DEMO_TRUTH["L"] / DiffDrive().L
    print(
        f"UMBmark: E_d = {correction['E_d']:.5f} (truth {e_d:.5f}), E_b = "
        f"{correction['E_b']:.5f} (truth {e_b:.5f}); it sees no lag, delay or mean radius"
    )
    print(
        f"{len(logs)} logs, {sum(len(g.t) for g in logs)} samples, "
        f"{time.perf_counter() - start:.1f} s; wrote {out}/model.json, {out}/fit.png"
    )
    return fit


# deprecated: the ``identify`` subcommand moved to diffwmr_cli.commands.identify
__getattr__ = moved(
    __name__,
    {
        "configure": "diffwmr_cli.commands.identify",
        "main": "diffwmr_cli.commands.identify:run",
        **dict.fromkeys(("POOR_FIT_EXIT", "FILES", "MAX_DELAY"), "diffwmr_cli.commands.identify"),
    },
)
