"""Book-style figures for the optimal velocity profile (book 3.4, Example 3.17).

The maximum-speed curve ``u̇(u)``, the forward (accelerating) sweep under it and the backward
(braking) sweep under that, which is the profile, ``v(t)`` and ``ω(t)``; then the same path
with a speed limit, a differential drive's wheel-speed limit and a start/stop at rest, and a
tracking controller following the profile.

Usage:
    python -m experiments.book.section_3_4 --out out/profile
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.controllers import make
from diffwmr.plot import plot_rollout
from diffwmr.velocity_profile import plot_velocity_profile


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/profile", help="output directory")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    problem = book.profile_example("3.17")
    profile = problem.run()
    plot_velocity_profile(
        profile, title=f"Example 3.17: {problem.title}", path=out / "example_3.17_profile.png"
    )
    k = np.abs(profile.curvature[profile.turn_index])
    print(f"Example 3.17: total time {float(profile.total_time):.4f} s")
    for u, kappa, v in zip(profile.u[profile.turn_index], k, profile.speed[profile.turn_index]):
        print(f"  turn point u = {u:.3f}: |κ| = {kappa:.3f} 1/m, v = {v:.4f} ≈ √(4/|κ|) m/s")
    print(f"  speed range {profile.speed.min():.3f} … {profile.speed.max():.3f} m/s")

    limited = problem.run(v_max=1.5, v_start=0.0, v_end=0.0, wheel_speed_max=1.6, track_width=0.2)
    plot_velocity_profile(
        limited,
        title="Example 3.17 path: v ≤ 1.5, wheel speeds ≤ 1.6 (L = 0.2), from and to rest",
        path=out / "profile_limited.png",
    )
    print(f"with limits and rest at both ends: total time {float(limited.total_time):.4f} s")

    ctrl = make("mpc_tracking", dt=0.01, v_max=2.5, omega_max=15.0)
    steps = int(float(profile.total_time) / 0.01)
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains,
        jnp.array([1.0, -0.05, 1.4]),
        profile,
        dt=0.01,
        steps=steps,
    )
    d = np.asarray(metrics.errors(r, profile).position)
    print(f"MPC (|v| ≤ 2.5) following the profile: final error {d[-1]:.2e} m, max {d.max():.2e} m")
    plot_rollout(
        r, profile, title="MPC following the Example 3.17 profile", path=out / "profile_mpc.png"
    )
    print(f"wrote figures to {out}")


if __name__ == "__main__":
    main()
