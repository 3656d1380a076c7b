"""Identification of issue 30's robot (:data:`robot.ISSUE_ROBOT`: a continuous 60 ms motor
lag, one 50 ms sample of delay, unequal wheels), from three logs of 30 s with 1 mm / 2 mrad
of noise, with each lag model: truth, estimate ± σ, how many σ off, and the residual tests.

    python -m experiments.identify
"""

from __future__ import annotations

import time

import jax

from diffwmr import identified
from diffwmr.identify import fitting as identify

from . import robot

NOISE = (1e-3, 1e-3, 2e-3)  # m, m, rad
SAMPLES = 600  # per log: 30 s at 50 ms


def logs():
    """The three noisy logs of the issue's robot."""
    out = []
    for i in range(3):
        t, u = robot.commands(SAMPLES, i)
        q = robot.simulate(t, u, robot.ISSUE_ROBOT, robot.ISSUE_NOMINAL)
        out.append(identify.Log(f"log{i}", t, robot.noisy(q, NOISE, 100 + i), u))
    return out


def main():
    jax.config.update("jax_enable_x64", True)
    nominal = identified.nominal_model("diff_drive", robot.ISSUE_NOMINAL)
    data = logs()
    for lag in identified.LAGS:
        start = time.perf_counter()
        fit = identify.fit(data, "diff_drive", nominal, lag=lag)
        print(f"\n--lag {lag} ({time.perf_counter() - start:.0f} s, delay {fit.params['delay']})")
        print("| parameter | truth | estimate ± σ | off by | Laplace σ | off by |")
        print("|---|---|---|---|---|---|")
        for name in ("r_right", "r_left", "L", "tau"):
            value, truth = fit.params[name], robot.ISSUE_ROBOT[name]
            sd, laplace = fit.std[name], fit.std_laplace[name]
            print(
                f"| {name} | {truth:g} | {value:.6g} ± {sd:.2g} | {abs(value - truth) / sd:.1f} σ "
                f"| {laplace:.2g} | {abs(value - truth) / laplace:.1f} σ |"
            )
        tests = fit.tests
        worst = min(
            {**tests["whiteness"], **tests["cross_correlation"]}.items(), key=lambda kv: kv[1]["p"]
        )
        print(
            f"residual tests: failed {tests['failed'] or 'none'}; "
            f"least p {worst[0]} {worst[1]['p']:.2g}"
        )
        for text in fit.warnings + fit.failures:
            print(f"  {text}")


if __name__ == "__main__":
    main()
