"""Book-style figures for predictive, PSO-based and visual control (book 3.3, Examples
3.13–3.16), plus a comparison of MPC with its constrained variant and the fuzzy law.

For 3.13–3.15: path, robot-frame tracking errors and commands (the figure of
``section_3_3_tracking``). PSO is stochastic: 3.14/3.15 are also run for a few seeds. For 3.16:
the path, the commands, and the feature's trajectory in the 1024×768 image.

Usage:
    python -m experiments.book.section_3_3_predictive --out out/predictive
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.controllers import make
from diffwmr.controllers.visual import goal_image, in_image, project
from experiments.book.section_3_3_tracking import example_figure

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)

TRACKING = ("3.13", "3.14", "3.15")


def second_half_error(rollout, reference):
    d = np.asarray(metrics.errors(rollout, reference).position)
    return d[len(d) // 2 :].max(), d[-1]


def pso_seeds(num, seeds=(0, 1, 2, 3)):
    """Max error over the second half and final error of a PSO example for several seeds."""
    setup = book.example(num)
    horizon = 1 if num == "3.14" else 3
    rows = []
    for seed in seeds:
        ctrl = make("pso_tracking", dt=setup.dt, horizon=horizon, seed=seed)
        r = setup._replace(controller=ctrl).run()
        rows.append((seed, *second_half_error(r, setup.reference)))
    return rows


def visual_figure(path):
    """Example 3.16: path, commands and the feature's image-plane trajectory."""
    setup = book.example("3.16")
    r = setup.run()
    t, q, u = (np.asarray(a) for a in r)
    camera = setup.gains.camera
    goal = jnp.array([setup.reference.x, setup.reference.y, 0.0])
    images = jax.vmap(lambda pose: project(camera, pose, goal))(jnp.asarray(q))
    p = np.asarray(images.p)
    seen = np.asarray(jax.vmap(lambda im: in_image(camera, im))(images))
    p0 = np.asarray(goal_image(camera, q[0]))
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    ax.plot(q[:, 0], q[:, 1], "C0", label="robot")
    ax.plot(q[0, 0], q[0, 1], "o", color="C2", label="start")
    ax.plot(float(goal[0]), float(goal[1]), "kx", ms=10, mew=2, label="goal point")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="path")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    ax.plot(p[seen, 0], p[seen, 1], "C1.-", ms=2, lw=0.8, label="feature")
    ax.plot(p[0, 0], p[0, 1], "o", color="C2", label="start")
    ax.plot(*p0, "k+", ms=14, mew=2, label="goal image p0")
    ax.set(
        xlim=(0, float(camera.width)),
        ylim=(float(camera.height), 0),  # image rows grow downwards
        aspect="equal",
        xlabel="x [px]",
        ylabel="y [px]",
        title="feature in the image",
    )
    ax.legend(fontsize=8)
    for ax, k, name in ((axes[1, 0], 0, "v [m/s]"), (axes[1, 1], 1, "ω [rad/s]")):
        ax.step(t[:-1], u[:, k], where="post")
        ax.set(xlabel="t [s]", ylabel=name)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Example 3.16: {setup.title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    stopped = np.flatnonzero(np.all(u == 0, axis=1))
    return (
        np.hypot(q[-1, 0] - float(goal[0]), q[-1, 1] - float(goal[1])),
        np.linalg.norm(p[-1] - p0),
        float(t[stopped[0]]) if len(stopped) else float("nan"),
    )


def constrained_figure(path, v_max=0.4, omega_max=3.0):
    """MPC under tight limits: saturating the first move vs limits inside the QP, and the fuzzy
    law, on the book's set-up. With the book's weights the moves are weakly coupled, so the
    constrained optimum's first move is close to the clipped unconstrained one."""
    setup = book.example("3.13")
    runs = {
        "MPC, saturated move": make("mpc_tracking", dt=setup.dt, v_max=v_max, omega_max=omega_max),
        "MPC, constrained QP": make(
            "mpc_tracking", dt=setup.dt, v_max=v_max, omega_max=omega_max, constrained=True
        ),
    }
    fig, (ax_e, ax_w) = plt.subplots(1, 2, figsize=(12, 4))
    summary = []
    for k, (label, ctrl) in enumerate(runs.items()):
        r = setup._replace(controller=ctrl).run()
        d = np.asarray(metrics.errors(r, setup.reference).position)
        style = dict(color=f"C{k}", ls="-" if k == 0 else ":", lw=2.5 - k, label=label)
        ax_e.semilogy(r.t, np.maximum(d, 1e-6), **style)
        ax_w.step(r.t[:-1], r.u[:, 1], where="post", **style)
        summary.append((label, float(metrics.ise(r, setup.reference))))
    fuzzy = make("fuzzy_tracking")
    r = dw.simulate(
        setup.model,
        fuzzy,
        fuzzy.default_gains,
        setup.q0,
        setup.reference,
        dt=setup.dt,
        steps=setup.steps,
    )
    d = np.asarray(metrics.errors(r, setup.reference).position)
    ax_e.semilogy(r.t, np.maximum(d, 1e-6), "C2--", label="fuzzy (TS, no limits)")
    summary.append(("fuzzy (TS, no limits)", float(metrics.ise(r, setup.reference))))
    ax_e.set(xlabel="t [s]", ylabel="position error [m]", xlim=(0, 8))
    ax_w.set(xlabel="t [s]", ylabel="ω [rad/s]", xlim=(0, 3))
    for ax in (ax_e, ax_w):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Example 3.13 set-up with |v| ≤ {v_max}, |ω| ≤ {omega_max}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/predictive", help="output directory")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for num in TRACKING:
        r = example_figure(num, out / f"example_{num}_tracking.png")
        worst, final = second_half_error(r, book.example(num).reference)
        print(f"Example {num}: max error over the second half {worst:.2e} m, final {final:.2e} m")
    for num in ("3.14", "3.15"):
        for seed, worst, final in pso_seeds(num):
            print(f"  {num} seed {seed}: second half max {worst:.2e} m, final {final:.2e} m")
    distance, pixels, t_stop = visual_figure(out / "example_3.16_visual.png")
    print(
        f"Example 3.16: final distance to the goal {distance:.2e} m, image error {pixels:.2f} px, "
        f"stopped at t = {t_stop:.2f} s"
    )
    for label, ise in constrained_figure(out / "mpc_constrained.png"):
        print(f"  {label:24s} ISE {ise:.3e} m²s")
    print(f"wrote figures to {out}")


if __name__ == "__main__":
    main()
