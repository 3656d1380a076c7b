"""Identification of a ten-minute map-frame log (issue 41): :data:`robot.ISSUE_ROBOT`
driven for 600 s at 20 Hz, its logged poses corrected every 30 s by a rigid shift (up to
0.3 m and 0.05 rad), 1 mm / 2 mrad of noise; fitted in windows (``--window``'s default):
truth, estimate ± σ, how many σ and per cent off, and the time taken.

    python -m experiments.identify.long_log
"""

from __future__ import annotations

import time

import jax

from diffwmr import identified
from diffwmr.identify import fitting as identify

from . import robot


def main(seconds=600.0, seed=1):
    jax.config.update("jax_enable_x64", True)
    nominal = identified.nominal_model("diff_drive", robot.ISSUE_NOMINAL)
    t, q, u = robot.map_frame_run(seconds, seed)
    start = time.perf_counter()
    fit = identify.fit([identify.Log("map", t, q, u)], "diff_drive", nominal, max_delay=2)
    took = time.perf_counter() - start
    truth = {**robot.ISSUE_ROBOT, "delay_s": 0.05}
    print(f"{seconds:g} s, {len(t)} samples, {len(fit.extra['windows'])} windows, {took:.0f} s")
    print("| parameter | truth | estimate ± σ | off by |")
    print("|---|---|---|---|")
    rows = [(n, fit.params[n], fit.std[n]) for n in ("r_right", "r_left", "L", "tau")]
    rows.append(("delay_s", fit.extra["delay_s"], fit.extra["delay_s_std"]))
    for name, value, sd in rows:
        off = value - truth[name]
        print(
            f"| {name} | {truth[name]:g} | {value:.6g} ± {sd:.2g} | {abs(off) / sd:.1f} σ, "
            f"{100 * abs(off) / truth[name]:.3f} % |"
        )
    print(f"rms {1e3 * fit.rms_position:.3g} mm, {1e3 * fit.rms_heading:.3g} mrad; "
          f"explained motion {fit.extra['explained_motion']:.6f}")
    for text in fit.warnings + fit.failures:
        print(f"  {text}")
    return fit


if __name__ == "__main__":
    main()
