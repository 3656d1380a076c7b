"""The leaderboard's config: the laws, the one training distribution, budget and goals,
the stress study and the sweeps. ``FULL`` is the experiment; ``QUICK`` the same at toy sizes
(one law), for the test suite. The resolved config is written to ``DIR/config.json``."""

from __future__ import annotations

import copy

# Every tracking law of the book on the figure eight (its example, its free parameters).
# PSO-based control (3.14, 3.15) is left out: it costs ~70 ms per scenario-second on a CPU
# core here (a swarm per control step), 400× the linear law — no tuning budget or 10⁵
# scenario study fits.
LAWS = [
    {"example": "3.7"},  # moving point (Ackermann car): K_v, K_phi
    {"example": "3.8", "pole_design": "wn_zeta"},  # feedback linearisation: ω_n, ζ per axis
    {"example": "3.9"},  # linear: ζ, g
    {"example": "3.10"},  # nonlinear: ζ, g
    {"example": "3.11"},  # periodic: ζ, g
    {"example": "3.12"},  # four-state: ζ, g
    # MPC: the weights Q, R; the book's horizon and limits, stated
    {
        "example": "3.13",
        "controller_options": {"horizon": 4, "v_max": 1.0, "omega_max": 15.0},
        "slow": True,
    },
    # Takagi–Sugeno: the 24 vertex gains K (u_fb = −Σ h_i K_i e), about the book-style design
    {"example": "3.9", "controller": "fuzzy_tracking", "gains": {"K": {"lo": -60.0, "hi": 10.0}}},
    # a learned residual on the linear law (3.9): an MLP 5-32-32-2 (1346 weights, zero output
    # layer: it starts as the book law), trained by Adam in reverse mode through the simulator
    # with 100-step truncated back-propagation; unbounded weights: no swarm. 2000 training
    # scenarios (with 200 its weights overfit: the held-out p95 late error rose)
    {
        "example": "3.9",
        "controller": "residual",
        "controller_options": {"base": "linear_tracking", "hidden": [32, 32]},
        "tuning": {
            "n_train": 2000,
            "n_validation": 1000,
            "tuner": {
                "method": "adam",
                "checkpoint_every": 0,
                "gradient": {"steps": 40, "chunk": 5, "learning_rate": 0.002, "window": 100},
            },
        },
    },
]

TRAINING = {
    "q0_box": [0.3, 0.3, 2.0],  # starts off the reference: ±0.3 m, ±2 rad
    "measurement_std": [0.01, 0.01, 0.02],  # m, m, rad
    "slip_std": [0.0, 0.0],
    "mismatch": 0.1,  # ±10 % of every plant parameter: wheel radius and track width (wheelbase)
    "delay": [0, 3],  # actuator delay, steps
    "actuator": {"u_max": [1.0, 15.0]},  # the book's saturation (Example 3.13): m/s, rad/s
}

# the default goals of diffwmr tune (tuning.goals): no divergence, success no lower than the
# book gains', then the least 95th-percentile late error; success as the standard criteria
# judge it (within 2 cm and 0.5 rad from 5 s on)
GOALS = {}

FULL = {
    "seed": 0,
    "laws": LAWS,
    "scenarios": TRAINING,
    "goals": GOALS,
    # the same budget for every law: swarm, then gradient (the same goal evaluations)
    "tuning": {
        "n_train": 400,
        "n_validation": 400,
        # the paired check of the best candidates (tuning.run.first_passing): large enough to
        # see a 0.1-point loss of success or a divergence rate of 3e-4 (3.9 and 3.8 passed
        # a 1000-scenario check with both, and lost on the 100 000-scenario stress study)
        "validation_study": 20_000,
        "tuner": {
            "method": "hybrid",
            "checkpoint_every": 0,
            "pso": {"particles": 12, "generations": 8, "chunk": 4},
            "gradient": {"steps": 10, "chunk": 5, "learning_rate": 0.1},
        },
    },
    # the paired study book vs tuned: the training distribution, other seeds (held out)
    # (MPC, the slow law, at the same sizes: its 100 000 took 498 s for both gain sets on 2 cores)
    "stress": {"n_scenarios": 100_000, "n_scenarios_slow": 100_000, "seed": 1, "chunk_size": 8192},
    # one axis at a time, the others at their training level
    "sweeps": {
        "n_scenarios": 1000,
        "n_scenarios_slow": 1000,
        "delay": [0, 3, 6],  # steps (fixed)
        "measurement_scale": [0.0, 2.0, 4.0],  # × the training σ
        "mismatch": [0.0, 0.15, 0.3],  # relative half-width
        "saturation_scale": [0.3, 0.6, 1.0],  # × the book's |v|, |ω| limits
    },
    "worst_paths": 1,
}

QUICK = copy.deepcopy(FULL) | {
    "laws": [LAWS[2]],
    # the full budget's method and schedule, smaller
    "tuning": FULL["tuning"]
    | {"n_train": 8, "n_validation": 8, "validation_study": 32}
    | {
        "tuner": FULL["tuning"]["tuner"]
        | {
            "pso": {"particles": 4, "generations": 2, "chunk": 2},
            "gradient": {"steps": 2, "chunk": 2, "learning_rate": 0.1},
        }
    },
    # the validation and stress studies of one size compile once
    "stress": FULL["stress"] | {"n_scenarios": 32, "n_scenarios_slow": 32, "chunk_size": 256},
    "sweeps": {
        "n_scenarios": 32,
        "n_scenarios_slow": 8,
        "delay": [6],
        "measurement_scale": [4.0],
        "mismatch": [0.3],
        "saturation_scale": [0.3],
    },
}

AXES = {
    "delay": "actuator delay [steps]",
    "measurement_scale": "measurement noise σ [× training σ]",
    "mismatch": "plant mismatch [± relative]",
    "saturation_scale": "saturation [× book |v|, |ω| limits]",
}


def sweep_table(training, axis, value):
    """The ``[scenarios]`` table with one stress ``axis`` set to ``value``, the rest as in
    ``training``."""
    table = copy.deepcopy(training)
    if axis == "delay":
        table["delay"] = [int(value), int(value)]
    elif axis == "measurement_scale":
        table["measurement_std"] = [value * s for s in training["measurement_std"]]
    elif axis == "mismatch":
        table["mismatch"] = float(value)
    elif axis == "saturation_scale":
        table["actuator"] = {"u_max": [value * u for u in training["actuator"]["u_max"]]}
    else:
        raise ValueError(f"stress axis must be one of {list(AXES)}, got {axis!r}")
    return table
