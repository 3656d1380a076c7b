"""Book-style figures for control to a reference pose and along a path (book 3.2,
Examples 3.1 and 3.3–3.6).

For every example: the robot's path with its start, the goal and the law's construction (the
intermediate point, the circle and tangent line, the line segments), and the commands over
time. Then, for each pose law, paths from eight starts around the goal (as the book's
multi-start figures).

Usage:
    python -m experiments.book.section_3_2 --out out/section_3_2
"""

from __future__ import annotations

import argparse
import math
import textwrap
from pathlib import Path

import jax
import matplotlib
import numpy as np

import diffwmr as dw
from diffwmr import book
from diffwmr.controllers.pose import intermediate_target, line_circle_geometry

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)

EXAMPLES = ("3.1", "3.3", "3.4", "3.5", "3.6")


def _pose_arrow(ax, q, color, scale=0.25, **kw):
    ax.arrow(
        q[0],
        q[1],
        scale * math.cos(q[2]),
        scale * math.sin(q[2]),
        head_width=0.08,
        color=color,
        **kw,
    )


def _construction(ax, setup, q0):
    """Draw what the law builds: intermediate point, circle and tangent, segments."""
    name = setup.name
    if name == "3.6":
        p = np.asarray(setup.reference.points)
        ax.plot(p[:, 0], p[:, 1], "k--", lw=1, label="segments")
        for i, (x, y) in enumerate(p, 1):
            ax.annotate(f"$T_{i}$", (x, y), textcoords="offset points", xytext=(4, 4))
        return
    goal = setup.reference
    ax.plot(goal.x, goal.y, "kx", ms=10, mew=2, label="goal")
    if name in ("3.3", "3.4", "3.5"):
        _pose_arrow(ax, (goal.x, goal.y, goal.phi), "k")
    if name == "3.3":
        xt, yt = intermediate_target(goal.sample(0.0), setup.gains.r)
        ax.plot(float(xt), float(yt), "^", color="C1", label="intermediate point")
    if name == "3.5":
        geo = line_circle_geometry(jax.numpy.asarray(q0), (goal.x, goal.y, goal.phi), setup.gains.R)
        a = np.linspace(0, 2 * np.pi, 200)
        R = setup.gains.R
        ax.plot(
            float(geo.cx) + R * np.cos(a),
            float(geo.cy) + R * np.sin(a),
            "C1:",
            lw=1,
            label="circle",
        )
        zone = setup.gains.curve_zone / 2
        ax.plot(
            float(geo.cx) + zone * np.cos(a),
            float(geo.cy) + zone * np.sin(a),
            "C1",
            lw=0.5,
            alpha=0.5,
            label="curve zone",
        )
        ax.plot(
            [q0[0], float(geo.xt)], [q0[1], float(geo.yt)], "C1--", lw=1, label="tangent at start"
        )


def example_figure(num, path):
    """Path with the law's construction and the commands of the book's example ``num``."""
    setup = book.example(num)
    r = setup.run()
    t, q, u = (np.asarray(a) for a in r)
    fig, (ax, ax_v, ax_w) = plt.subplots(
        1, 3, figsize=(14, 4.3), gridspec_kw={"width_ratios": [1.3, 1, 1]}
    )
    _construction(ax, setup, np.asarray(setup.q0))
    ax.plot(q[:, 0], q[:, 1], "C0", lw=1.5, label="robot")
    ax.plot(q[0, 0], q[0, 1], "o", color="C2", label="start")
    _pose_arrow(ax, q[0], "C2")
    _pose_arrow(ax, q[-1], "C3")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="path")
    ax.legend(fontsize=7)
    turn = "α [rad]" if setup.model.command == "ackermann" else "ω [rad/s]"
    for a, k, label in ((ax_v, 0, "v [m/s]"), (ax_w, 1, turn)):
        a.step(t[:-1], u[:, k], where="post", lw=1.1)
        a.set(xlabel="t [s]", ylabel=label)
    for a in (ax, ax_v, ax_w):
        a.grid(alpha=0.3)
    fig.suptitle(f"Example {num}: {setup.title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return r


def many_starts_figure(num, path, n=8, radius=2.5):
    """Paths of example ``num``'s law from ``n`` starts on a circle about the goal, each
    heading towards the goal's side of the circle (as the book's multi-start figures)."""
    setup = book.example(num)
    goal = setup.reference
    angles = 2 * np.pi * np.arange(n) / n
    q0 = np.stack(
        [goal.x + radius * np.cos(angles), goal.y + radius * np.sin(angles), angles + np.pi / 2], -1
    )
    r = setup.run(q0=q0)
    q_end = np.asarray(r.q[:, -1])
    missed = np.hypot(q_end[:, 0] - goal.x, q_end[:, 1] - goal.y) > GOAL_REACHED
    panels = 2 if missed.any() else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.2 * panels + 1.6, 6.4), squeeze=False)
    xy = np.asarray(r.q[..., :2]).reshape(-1, 2)
    lo, hi = xy.min(0), xy.max(0)
    margin = 0.05 * float(np.max(hi - lo)) + 0.3
    near = radius + 1.0
    frames = [((goal.x - near, goal.x + near), (goal.y - near, goal.y + near), "near the goal")]
    if missed.any():  # every path whole, however far the lost starts run
        frames.append(((lo[0] - margin, hi[0] + margin), (lo[1] - margin, hi[1] + margin),
                       "whole paths"))
    for ax, (xlim, ylim, what) in zip(axes[0], frames):
        for k in range(n):
            q = np.asarray(r.q[k])
            style = ":" if missed[k] else "-"
            label = f"start {k}" + (" — misses the goal" if missed[k] else "")
            ax.plot(q[:, 0], q[:, 1], style, lw=1.1, color=f"C{k % 10}", label=label)
            _pose_arrow(ax, q0[k], f"C{k % 10}", scale=0.3)
        ax.plot(goal.x, goal.y, "kx", ms=10, mew=2, label="goal")
        _pose_arrow(ax, (goal.x, goal.y, goal.phi), "k", scale=0.4)
        ax.set(xlabel="x [m]", ylabel="y [m]", xlim=xlim, ylim=ylim, title=what)
        ax.set_aspect("equal", adjustable="datalim" if what == "whole paths" else "box")
        ax.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    title = f"Example {num}'s law from {n} starts"
    if missed.any():
        title += f": {missed.sum()} miss the goal (dotted)"
        fig.text(0.5, 0.01, textwrap.fill(MISSED_WHY.get(num, ""), 110), ha="center", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.11 if missed.any() else 0, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return r


GOAL_REACHED = 0.05  # m: a start whose final distance to the goal is larger misses it
MISSED_WHY = {
    "3.3": "Why: phase 1 steers to the goal's heading, not to the goal, with v = Kv D, and "
    "the robot stops only within d_tol of the goal. From these starts it leaves the "
    "intermediate point slightly off the goal's line, passes the goal more than d_tol to the "
    "side, and then D grows again: it drives on along the goal's heading, faster and faster. "
    "The book's own code does the same (tests/test_pose.py follows it step by step).",
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/section_3_2", help="output directory")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the book's double precision near the goal
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for num in EXAMPLES:
        r = example_figure(num, out / f"example_{num}.png")
        q = np.asarray(r.q[-1])
        print(f"Example {num}: final pose ({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f})")
    for num in ("3.3", "3.4", "3.5"):
        r = many_starts_figure(num, out / f"example_{num}_starts.png")
        goal = book.example(num).reference
        q = np.asarray(r.q[:, -1])
        D = np.hypot(q[:, 0] - goal.x, q[:, 1] - goal.y)
        e = np.abs(dw.wrap_angle(goal.phi - q[:, 2]))
        reached = D <= GOAL_REACHED
        print(
            f"Example {num}'s law from 8 starts: {reached.sum()} reach the goal (final D ≤ "
            f"{D[reached].max() if reached.any() else float('nan'):.4f} m, |e_φ| ≤ "
            f"{e[reached].max() if reached.any() else float('nan'):.4f} rad)"
            + (f"; starts {np.flatnonzero(~reached).tolist()} miss it (final D = "
               f"{', '.join(f'{d:.2f}' for d in D[~reached])} m): {MISSED_WHY.get(num, '')}"
               if (~reached).any() else "")
        )
    print(f"wrote the figures to {out}")


if __name__ == "__main__":
    main()
