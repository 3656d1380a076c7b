"""A robot diffwmr never saw, from logs to a tuned law on its user's path at its user's rate,
checked against the robot itself (issue 39):

    python -m experiments.own_robot [--out DIR] [--n N]

The robot (:data:`TRUTH`: issue 39's unequal wheels, a continuous 90 ms wheel lag, a 60 ms
command delay, wheels saturating at 7 rad/s, 50 Hz control, 3 mm / 0.01 rad pose noise) is
simulated in NumPy alone at 1 ms (:mod:`experiments.identify.robot` for the logs,
:mod:`.truth` for the closed loop). ``diffwmr identify`` fits three 30 s logs; ``diffwmr tune
--model --reference --dt 0.02`` tunes Example 3.9's law on the user's slower figure eight
(50 s, which the wheels can drive); ``diffwmr montecarlo --gains --compare`` predicts the
book's and the tuned gains' success rates; the true robot then runs both from the same
distribution of starts. The table goes to ``experiments/own_robot/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.identify import robot

from . import truth

TRUTH = {
    "r_right": 0.0335,
    "r_left": 0.0318,
    "L": 0.168,
    "tau": 0.09,
    "delay": 3,  # control periods of 20 ms: 60 ms
    "wheel_speed_max": 7.0,
    "u_max": (0.6, 6.0),
}
NOMINAL = {"L": 0.168, "r": 0.0335}
DT, PERIOD, NOISE, Q0_BOX = 0.02, 50.0, (0.003, 0.003, 0.01), (0.1, 0.1, 0.3)

SCENARIOS = """[scenarios]
q0_box = [0.1, 0.1, 0.3]
slip_std = [0.0, 0.0]
[scenarios.actuator]
u_max = [0.6, 6.0]
wheel_speed_max = [7.0, 7.0]
"""
TUNE = """[scenarios]
n_train = 64
n_validation = 64
[validation]
n_scenarios = 400
[tuner]
checkpoint_every = 0
[tuner.pso]
particles = 8
generations = 6
chunk = 3
[tuner.gradient]
steps = 6
chunk = 3
learning_rate = 0.1
"""


def _cli(argv):
    """``diffwmr ARGV`` as a user runs it: its own process (identify's float64 stays there)."""
    done = subprocess.run([sys.executable, "-m", "diffwmr_cli", *argv], capture_output=True,
                          text=True)
    if done.returncode:
        raise SystemExit(f"diffwmr {' '.join(argv)} failed ({done.returncode}):\n{done.stderr}")
    return done.stdout


def write_inputs(out):
    """Three logs of the true robot, the user's reference and the scenarios file."""
    logs = []
    for i in range(3):
        t, u = robot.commands(1500, i, dt=DT)
        u = 0.4 * u  # gentle runs: the wheels stay below their 7 rad/s
        q = robot.simulate(t, u, TRUTH, NOMINAL, substeps=20)
        q = robot.noisy(q, NOISE, 100 + i)
        path = out / f"log{i}.csv"
        rows = np.column_stack([t, q, u])
        np.savetxt(path, rows, delimiter=",", header="t,x,y,phi,v,omega", comments="")
        logs.append(str(path))
    t = np.arange(0.0, PERIOD + 1e-9, 0.1)
    x, y, *_ = truth.figure_eight(t, PERIOD)
    np.savetxt(out / "ref.csv", np.column_stack([t, x, y]), delimiter=",", header="t,x,y",
               comments="")
    (out / "robot.toml").write_text(SCENARIOS)
    (out / "tune.toml").write_text(TUNE)
    return logs


def true_success(gains, n, seed):
    """The true robot's success rate of ``gains`` (ζ, g) over ``n`` starts."""
    rng = np.random.default_rng(seed)
    x, y, phi, _, _ = truth.figure_eight(0.0, PERIOD)
    q0 = np.array([x, y, phi]) + np.asarray(Q0_BOX) * rng.uniform(-1, 1, (n, 3))
    steps = int(round(PERIOD / DT))
    q = truth.closed_loop(TRUTH, NOMINAL, gains, q0, PERIOD, DT, steps, NOISE, seed + 1)
    ok = truth.success(q, PERIOD, DT)
    return float(ok.mean()), ok


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/own_robot")
    p.add_argument("--n", type=int, default=1000, help="scenarios of each study")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    logs = write_inputs(out)
    log_flags = [x for path in logs for x in ("--log", path)]
    _cli(["identify", *log_flags, "--nominal", "L=0.168,r=0.0335", "--out", str(out / "id"),
          "--force"])
    model = json.loads((out / "id" / "model.json").read_text())
    common = ["--scenarios", str(out / "robot.toml"), "--no-progress", "--force"]
    tune = _cli(["tune", "--config", str(out / "tune.toml"), "--model", str(out / "id/model.json"),
                 "--reference", str(out / "ref.csv"), "--dt", str(DT), "--out",
                 str(out / "tune"), *common])
    result = json.loads((out / "tune" / "result.json").read_text())
    # the study under the model's conditions (±max(3σ, 0.5 %) mismatch), and under the one
    # robot that the true robot is (mismatch = 0, given explicitly: it wins over the model's)
    (out / "robot0.toml").write_text(SCENARIOS.replace("slip_std", "mismatch = 0.0\nslip_std"))
    predicted = {}
    for name, scenarios in (("mc", "robot.toml"), ("mc0", "robot0.toml")):
        study = _cli(["montecarlo", "--gains", str(out / "tune/result.json"), "--compare",
                      "--n", str(args.n), "--no-plots", "--out", str(out / name), *common,
                      "--scenarios", str(out / scenarios)])
        predicted[name] = [json.loads((out / name / f).read_text())["success_rate"]
                           for f in ("summary.json", "summary_2.json")]
    book = (0.9, 85.0)
    tuned = (result["all_gains"]["zeta"], result["all_gains"]["g"])
    measured = [true_success(g, args.n, 7)[0] for g in (book, tuned)]
    rows = [
        "| gains | ζ | g | predicted, model's conditions (±0.5 % mismatch) | predicted, "
        "mismatch = 0 | true robot (NumPy, 1 ms) | differences (points) |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, (label, g) in enumerate(zip(("book", "tuned"), (book, tuned))):
        a, b, m = predicted["mc"][k], predicted["mc0"][k], measured[k]
        rows.append(f"| {label} | {g[0]:.4g} | {g[1]:.4g} | {a:.1%} | {b:.1%} | {m:.1%} | "
                    f"{100 * (a - m):+.1f}, {100 * (b - m):+.1f} |")
    fit = {k: model["params"][k] for k in ("r_right", "r_left", "L", "tau", "delay")}
    text = "\n".join(
        [
            "# A robot of one's own: identify → tune → montecarlo vs the true robot",
            "",
            "`python -m experiments.own_robot` (module docstring: the robot, the path, the "
            "flags). "
            f"Truth r_R {TRUTH['r_right']}, r_L {TRUTH['r_left']}, L {TRUTH['L']} m, "
            f"τ {TRUTH['tau']} s, delay 0.06 s, wheels ≤ 7 rad/s, 50 Hz; identified "
            + ", ".join(f"{k} {v:.4g}" for k, v in fit.items())
            + f" (delay_s {model.get('delay_s')}). {args.n} scenarios each (starts ±"
            f"{Q0_BOX[0]} m, ±{Q0_BOX[2]} rad); the true robot's starts are its own draws.",
            "",
            *rows,
            "",
            f"Wall time {time.perf_counter() - start:.0f} s. tune printed:",
            "",
            "```",
            *tune.strip().splitlines()[:3],
            "```",
            "",
            "montecarlo printed:",
            "",
            "```",
            *study.strip().splitlines()[-3:-1],
            "```",
            "",
        ]
    )
    floor = 100 * (predicted["mc0"][0] - predicted["mc"][0])
    text += (
        f"\nEach rate has a sampling error of about ±{100 * (0.06 * 0.94 / args.n) ** 0.5:.1f} "
        f"points at {args.n} scenarios (the study's and the robot's are independent draws). "
        "The model's conditions keep a floor of ±0.5 % mismatch on every wheel "
        "(identified.MISMATCH_FLOOR: wear, load) that the true robot, one fixed robot, does "
        f"not have; dropping it moves the book's predicted rate by {floor:+.1f} points.\n"
    )
    Path(__file__).with_name("RESULTS.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
