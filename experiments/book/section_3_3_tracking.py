"""Book-style figures for trajectory tracking (book 3.3, Examples 3.7–3.12).

For every example: the reference and the robot's path, the tracking errors in the robot frame
``(e_x, e_y, e_φ)`` and the commands. Then a comparison of every tracking law from the same
start ``(1.1, 0.8, 0)`` on the figure eight.

Usage:
    python -m experiments.book.section_3_3_tracking --out out/tracking
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import matplotlib
import numpy as np

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.controllers import make, robot_frame_error
from diffwmr.plot import reference_path
from diffwmr.references import FigureEight

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)

EXAMPLES = ("3.7", "3.8", "3.9", "3.10", "3.11", "3.12")

# every law on a differential drive from the same start, at Ts = 0.033 for 30 s
COMPARISON = (
    ("moving_point (no feedforward)", "moving_point", {"drive": "diff"}),
    ("feedback_linearization", "feedback_linearization", {"dt": 0.033}),
    ("linear_tracking", "linear_tracking", {}),
    ("nonlinear_tracking", "nonlinear_tracking", {}),
    ("periodic_tracking", "periodic_tracking", {}),
    ("four_state_tracking", "four_state_tracking", {}),
    ("linear_tracking, constant gains", "linear_tracking", {"schedule": "constant"}),
)


def tracking_errors(rollout, reference):
    """(steps+1, 3) robot-frame errors ``(e_x, e_y, e_φ)`` at every sample."""
    ref = jax.vmap(reference.sample)(rollout.t)
    return np.asarray(jax.vmap(robot_frame_error)(rollout.q, ref.pose.T))


def example_figure(num, path):
    """Path, tracking errors and commands of the book's example ``num``; returns the rollout."""
    setup = book.example(num)
    r = setup.run()
    t, q, u = (np.asarray(a) for a in r)
    ref_xy = reference_path(setup.reference, t)
    e = tracking_errors(r, setup.reference)
    ackermann = setup.model.command == "ackermann" or setup.controller.command == "ackermann"
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    ax.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1, label="reference")
    ax.plot(q[:, 0], q[:, 1], "C0", lw=1.2, label="robot")
    ax.plot(q[0, 0], q[0, 1], "o", color="C2", label="start")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="path")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.plot(t, e[:, 0], label="$e_x$ [m]")
    ax.plot(t, e[:, 1], label="$e_y$ [m]")
    ax.plot(t, e[:, 2], label="$e_φ$ [rad]")
    ax.set(xlabel="t [s]", title="tracking error (robot frame)")
    ax.legend(fontsize=8)
    for ax, k, name in (
        (axes[1, 0], 0, "v [m/s]"),
        (axes[1, 1], 1, "α [rad]" if ackermann else "ω [rad/s]"),
    ):
        ax.step(t[:-1], u[:, k], where="post", lw=1.1)
        ax.set(xlabel="t [s]", ylabel=name)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Example {num}: {setup.title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return r


def comparison_figure(path, starts=((1.1, 0.8, 0.0), (1.3, 0.6, 2.8)), dt=0.033, T=30.0):
    """Every tracking law from the same start, one row per start: paths near the start and
    position errors. The book's start (first row) barely separates the Lyapunov laws; a
    large heading error (second row) shows where they differ."""
    reference = FigureEight()
    steps = book.book_steps(T, dt)
    fig, axes = plt.subplots(len(starts), 2, figsize=(13, 5 * len(starts)), squeeze=False)
    summary = []
    for (ax_path, ax_err), q0 in zip(axes, starts):
        for k, (label, name, config) in enumerate(COMPARISON):
            ctrl = make(name, **config)
            r = dw.simulate(
                dw.DiffDrive(), ctrl, ctrl.default_gains, q0, reference, dt=dt, steps=steps
            )
            t, q = np.asarray(r.t), np.asarray(r.q)
            d = np.asarray(metrics.errors(r, reference).position)
            style = "--" if "constant" in label else "-"
            ax_path.plot(q[:, 0], q[:, 1], style, color=f"C{k}", lw=1.2, label=label)
            ax_err.semilogy(t, np.maximum(d, 1e-6), style, color=f"C{k}", lw=1.2, label=label)
            summary.append((q0, label, d[len(d) // 2 :].max()))
        ref_xy = reference_path(reference, t)
        ax_path.plot(ref_xy[:, 0], ref_xy[:, 1], "k:", lw=1.5, label="reference")
        ax_path.plot(q0[0], q0[1], "ko", label="start")
        ax_path.set(
            xlabel="x [m]",
            ylabel="y [m]",
            aspect="equal",
            xlim=(q0[0] - 0.35, q0[0] + 0.35),
            ylim=(q0[1] - 0.25, q0[1] + 0.45),
            title=f"paths near the start {q0}",
        )
        ax_path.legend(fontsize=7)
        ax_err.set(xlabel="t [s]", ylabel="position error [m]", title="distance to the reference")
        for ax in (ax_path, ax_err):
            ax.grid(alpha=0.3)
    fig.suptitle(f"Trajectory tracking laws on the figure eight, differential drive, Ts = {dt} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/tracking", help="output directory")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for num in EXAMPLES:
        r = example_figure(num, out / f"example_{num}_tracking.png")
        d = np.asarray(metrics.errors(r, book.example(num).reference).position)
        print(
            f"Example {num}: max position error over the second half {d[len(d) // 2 :].max():.2e} m"
        )
    for q0, label, worst in comparison_figure(out / "tracking_comparison.png"):
        print(f"start {q0}: {label:34s} max position error over the second half {worst:.2e} m")
    print(f"wrote figures to {out}")


if __name__ == "__main__":
    main()
