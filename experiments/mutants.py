"""The mutants of the mutation check (:mod:`experiments.mutation`): each one small plausible
bug in a module that decides users' answers, the exact snippet it replaces (found exactly
once), the test files that must kill it and what a user would read wrong. Add one for each
new decision point."""

from __future__ import annotations

from typing import NamedTuple


class Mutant(NamedTuple):
    name: str
    path: str  # relative to the repository root
    original: str  # must occur exactly once in the module
    replacement: str
    tests: tuple  # test files (relative to the root) that must kill it
    why: str  # what a user would read wrong


ANSWERS = "tests/test_user_answers.py"

MUTANTS = (
    Mutant(
        "late_cvar_tail",
        "tuning/goals.py",
        'tail = objectives.aggregate(late, "cvar", goals.alpha, where=regular)',
        'tail = objectives.aggregate(late, "cvar", 1.0 - goals.alpha, where=regular)',
        (ANSWERS, "tests/test_goals.py"),
        "the exact late_cvar averages the 1 − α share instead of the α tail",
    ),
    Mutant(
        "regression_late_error_clause",
        "diffwmr/montecarlo/stats.py",
        "        or significantly_larger_late_error(comparison)\n",
        "",
        (ANSWERS, "tests/test_goals.py"),
        "a significantly larger p95 late error no longer refuses tuned gains",
    ),
    Mutant(
        "criterion_heading_unwrapped",
        "diffwmr/running.py",
        "return dx * dx + dy * dy, wrap_angle(ref.phi - q[2])",
        "return dx * dx + dy * dy, ref.phi - q[2]",
        (ANSWERS, "tests/test_metrics.py"),
        "a robot 0.1 rad off across ±π reads 6.18 rad off and fails",
    ),
    Mutant(
        "paired_difference_sign",
        "diffwmr/montecarlo/stats.py",
        "(y.astype(float) - x.astype(float) for _, x, y in flags())",
        "(x.astype(float) - y.astype(float) for _, x, y in flags())",
        (ANSWERS, "tests/test_montecarlo.py"),
        "the paired success difference reports a − b as b − a",
    ),
    Mutant(
        "laplace_degrees_of_freedom",
        "diffwmr/identify/fitting.py",
        "dof = 3 * float(mask.sum()) - len(names)",
        "dof = float(mask.sum()) - len(names)",
        (ANSWERS,),
        "the Laplace σ about √3 too wide",
    ),
    Mutant(
        "success_tolerance_strict",
        "diffwmr/metrics.py",
        "    inside = e.position <= criteria.tolerance\n",
        "    inside = e.position < criteria.tolerance\n",
        (ANSWERS, "tests/test_metrics.py"),
        "a stored run exactly at the tolerance fails",
    ),
    Mutant(
        "running_success_tolerance_strict",
        "diffwmr/metrics.py",
        "inside = totals.late_error <= c.tolerance",
        "inside = totals.late_error < c.tolerance",
        (ANSWERS, "tests/test_metrics.py"),
        "a study's run exactly at the tolerance fails",
    ),
    Mutant(
        "goal_success_tolerance_strict",
        "tuning/goals.py",
        "inside = late <= criteria.tolerance",
        "inside = late < criteria.tolerance",
        (ANSWERS, "tests/test_goals.py"),
        "the tuner's success goal differs from the study's at the tolerance",
    ),
    Mutant(
        "goal_heading_judged_strict",
        "tuning/goals.py",
        "inside = inside & (heading <= criteria.heading_tolerance)",
        "inside = inside & (heading < criteria.heading_tolerance)",
        (ANSWERS, "tests/test_goals.py"),
        "the tuner's success goal differs from the study's at the heading tolerance",
    ),
    Mutant(
        "cvar_tail_count_off_by_one",
        "diffwmr/metrics.py",
        "return max(1, min(int(n), math.ceil((1.0 - alpha) * n - 1e-9)))",
        "return max(1, min(int(n), math.ceil((1.0 - alpha) * n - 1e-9) + 1))",
        (ANSWERS, "tests/test_metrics.py"),
        "every CVaR averages one run too many",
    ),
    Mutant(
        "goal_quantile_index",
        "tuning/goals.py",
        "    pos = level * (n - 1)\n",
        "    pos = level * n\n",
        ("tests/test_goals.py",),
        "the late_p95 goal reads another percentile than the study's",
    ),
    Mutant(
        "study_quantile_index",
        "diffwmr/montecarlo/stats.py",
        "    h = (count - 1) * q\n",
        "    h = count * q\n",
        ("tests/test_montecarlo.py",),
        "a study's percentiles are not NumPy's",
    ),
    Mutant(
        "discordant_counts_swapped",
        "diffwmr/montecarlo/stats.py",
        '"only_a": sum(int(np.count_nonzero(x & ~y))',
        '"only_a": sum(int(np.count_nonzero(y & ~x))',
        (ANSWERS, "tests/test_montecarlo.py"),
        "comparison.json's only_a counts the runs only b passed",
    ),
    Mutant(
        "significance_both_ends",
        "diffwmr/montecarlo/stats.py",
        "and (lo > 0 or hi < 0):",
        "and (lo > 0 and hi < 0):",
        (ANSWERS, "tests/test_montecarlo.py"),
        "no paired difference is ever called significant",
    ),
    Mutant(
        "reversed_threshold",
        "diffwmr/montecarlo/stats.py",
        "int(np.count_nonzero(x > REVERSED_HEADING))",
        "int(np.count_nonzero(x > REVERSED_HEADING / 2))",
        (ANSWERS, "tests/test_goals.py"),
        "runs ending π/4 off are counted as tracking in reverse",
    ),
    Mutant(
        "wilson_centre",
        "diffwmr/montecarlo/stats.py",
        "centre = (p + z * z / (2 * n)) / (1 + z * z / n)",
        "centre = (p + z * z / n) / (1 + z * z / n)",
        ("tests/test_montecarlo.py",),
        "the success rate's interval is off centre",
    ),
    Mutant(
        "selection_book_misses_too",
        "tuning/report.py",
        'no_worse = row["tuned_normalised"] <= row["book_normalised"] + goals.SLACK',
        'no_worse = row["tuned_normalised"] < row["book_normalised"]',
        ("tests/test_goals.py",),
        "tuned gains as good as the book's on a goal both miss are refused",
    ),
    Mutant(
        "zero_threshold_floor",
        "tuning/goals.py",
        "    floor = 0.5 / n\n",
        "    floor = 1.0 / n\n",
        ("tests/test_goals.py",),
        "one diverged scenario against a zero threshold reads as met",
    ),
    Mutant(
        "divergence_nan",
        "diffwmr/metrics.py",
        "return ~finite | ~(max_error <= start_error + bound)",
        "return ~finite | (max_error > start_error + bound)",
        (ANSWERS, "tests/test_metrics.py"),
        "a run whose error is NaN is not counted as diverged",
    ),
    Mutant(
        "lag_exponent",
        "diffwmr/actuators.py",
        "jnp.exp(-h / jnp.where(active, tau, 1.0))",
        "jnp.exp(-jnp.where(active, tau, 1.0) / h)",
        ("tests/test_orientation.py",),
        "the command filter's time constant is dt² / τ",
    ),
    Mutant(
        "delay_off_by_one",
        "diffwmr/actuators.py",
        "zip(queue[j], u))",
        "zip(queue[j - 1], u))",
        (ANSWERS,),
        "a delay of n steps applies the command n − 1 steps late",
    ),
    Mutant(
        "rate_limit_per_step",
        "diffwmr/actuators.py",
        "jnp.clip(c - p, -r * dt, r * dt)",
        "jnp.clip(c - p, -r, r)",
        ("tests/test_orientation.py",),
        "a rate limit per second acts per step",
    ),
    Mutant(
        "rk4_weights",
        "diffwmr/integrators.py",
        "a + 2.0 * b + 2.0 * c + d",
        "a + 2.0 * b + c + 2.0 * d",
        ("tests/test_models.py",),
        "RK4 is not fourth order",
    ),
    Mutant(
        "rk4_stage",
        "diffwmr/integrators.py",
        "k3 = f(_axpy(0.5 * dt, k2, q), u)",
        "k3 = f(_axpy(0.5 * dt, k1, q), u)",
        (ANSWERS, "tests/test_models.py"),
        "RK4's third stage from the first slope",
    ),
    Mutant(
        "fit_heading_unwrapped",
        "diffwmr/identify/fitting.py",
        "wrap_angle(predicted[:, 2:] - q[:, 2:])",
        "(predicted[:, 2:] - q[:, 2:])",
        (ANSWERS,),
        "a log whose yaw is reported in (−π, π] is fitted wrong",
    ),
    Mutant(
        "arc_chord_angle",
        "diffwmr/plant.py",
        "    half = 0.5 * omega * h\n",
        "    half = omega * h\n",
        ("tests/test_plant.py",),
        "the exact integrator's arc bends twice as far as the robot turns",
    ),
    Mutant(
        "wheel_limit_one_wheel",
        "diffwmr/actuators.py",
        "rates = tuple(jnp.clip(w, -m, m) for w, m in zip(rates, top))",
        "rates = (jnp.clip(rates[0], -top[0], top[0]), rates[1])",
        ("tests/test_plant.py",),
        "wheel_speed_max holds the right wheel only",
    ),
    Mutant(
        "divergence_without_start_error",
        "diffwmr/metrics.py",
        "return ~finite | ~(max_error <= start_error + bound)",
        "return ~finite | ~(max_error <= bound)",
        ("tests/test_hostile4.py",),
        "a run from 5 m that converges is called diverged under a 2 m bound",
    ),
    Mutant(
        "continuous_goal_floor",
        "tuning/goals.py",
        "            hard[name] = values[name] / threshold\n",
        "            hard[name] = values[name] / jnp.maximum(threshold, floor)\n",
        ("tests/test_hostile4.py",),
        "late_p95 = 0.0001 reads as met at 2.3 mm (the rate's 0.5/n floor on metres)",
    ),
    Mutant(
        "feasibility_any_peak_passes",
        "diffwmr/feasibility.py",
        "return self.limit is not None and self.peak > self.limit",
        "return self.limit is not None and self.peak > 2 * self.limit",
        ("tests/test_setup.py",),
        "a reference needing 9.8 rad/s passes a 7 rad/s wheel limit",
    ),
    Mutant(
        "jump_heading_unwrapped",
        "diffwmr/identify/windows.py",
        "turn = np.abs(np.remainder(np.diff(q[:, 2]) + np.pi, 2 * np.pi) - np.pi)",
        "turn = np.abs(np.diff(q[:, 2]))",
        (ANSWERS,),
        "odometry's yaw wrapping at ±π cuts a log as if its frame jumped",
    ),
    Mutant(
        "box_muller_radius",
        "diffwmr/_noise.py",
        "radius = jnp.sqrt(-2 * jnp.log(_unit(w0, dtype, open_zero=True)))",
        "radius = jnp.sqrt(-jnp.log(_unit(w0, dtype, open_zero=True)))",
        ("tests/test_noise.py",),
        "every noise σ is 1/√2 of the one asked for",
    ),
)
