"""The identification demo (``diffwmr identify --demo``): logs simulated from a known truth
(a UMBmark square both ways and a figure eight), fitted, and compared with UMBmark's
closed-form correction (Borenstein & Feng 1996)."""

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
from diffwmr.book import example
from diffwmr.controllers import make
from diffwmr.controllers.path import LineSegmentsGains
from diffwmr.files import write_atomic, write_npz
from diffwmr.models import DiffDrive

from . import fitting
from .report import format_table, write

SQUARE = 4.0  # UMBmark's square side (m)
DT = 0.05  # demo sample time (s)
TRUTH_SUBSTEPS = 10
NOISE = (1e-3, 1e-3, 2e-3)  # demo pose noise σ (m, m, rad)
DEMO_TRUTH = {"r_right": 0.0303, "r_left": 0.03015, "L": 0.206, "tau": 0.08, "delay": 2}
"""The demo's robot: right wheel +1 %, left +0.5 %, track +3 % of ``DiffDrive()``, 80 ms
lag, two steps (0.1 s) of delay."""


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
        q = fitting.replay(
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
    logs = [fitting.read_log(p) for p in paths]
    fit = fitting.fit(logs)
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
