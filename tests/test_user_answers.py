"""The numbers users read, each pinned to a value computed another way (issue 44: each test
here kills a mutant the rest of the default suite let live; ``python -m experiments.mutation``).

- the exact and the smooth ``late_cvar`` goal (the mean of the ⌈(1 − α) n⌉ worst late errors),
  and its row in a tuning run's goal table;
- the clauses of ``significant_regression`` and the refusals of tuned gains, one at a time;
- the heading error across ±π through every path that judges it;
- the paired success difference's sign, value and interval;
- the identification's Laplace σ against ``sqrt(s² diag((JᵀJ)⁻¹))``, ``s² = Σr²/(3N − p)``,
  and its fit of headings logged wrapped into (−π, π].
"""

import copy
import math
import statistics

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from diffwmr_tuning import goals, run
from diffwmr_tuning.objectives import Objective
from diffwmr_tuning.report import rejections

import diffwmr as dw
from diffwmr import actuators, identified, metrics, montecarlo
from diffwmr.identify import fitting
from diffwmr.references import Circle, Pose
from diffwmr.simulate import Rollout
from tests import tiny_tuning

CRITERIA = metrics.Criteria(tolerance=0.02, settle_time=1.0, heading_tolerance=0.5)
LATE = 0.002 * np.arange(20)  # late errors 0, 0.002, …, 0.038 m


def _worst_mean(values, alpha):
    """The mean of the ⌈(1 − α) n⌉ largest ``values``, by sorting (NumPy)."""
    k = math.ceil((1.0 - alpha) * len(values) - 1e-9)
    return float(np.mean(np.sort(values)[-k:]))


def _goal_values(late, diverged, alpha, temperature=None, heading=None):
    q = np.zeros((len(late), len(goals.QUANTITIES)))
    q[:, goals.QUANTITIES.index("late_error")] = late
    if heading is not None:
        q[:, goals.QUANTITIES.index("late_heading")] = heading
    g = goals.Goals(alpha=alpha, soft=("late_cvar",))
    d = jnp.asarray(diverged)
    return goals.raw_values(g, Objective(), CRITERIA, jnp.asarray(q), d, temperature)


# --- late_cvar -----------------------------------------------------------------------------


@pytest.mark.parametrize("alpha, expected", [(0.9, 0.037), (0.75, 0.034)])
def test_the_exact_late_cvar_is_the_mean_of_the_worst_regular_runs(alpha, expected):
    late = np.append(LATE, 5.0)  # a diverged run: left out (the diverged goal counts it)
    diverged = np.arange(21) == 20
    exact = float(_goal_values(late, diverged, alpha)["late_cvar"])
    assert exact == pytest.approx(expected, rel=1e-12)
    assert exact == pytest.approx(_worst_mean(LATE, alpha), rel=1e-12)
    assert exact >= float(np.quantile(LATE, alpha))
    # the gradient phase's Rockafellar–Uryasev form: the same tail mean when (1 − α) n is whole
    smooth = float(_goal_values(late, diverged, alpha, temperature=1e-5)["late_cvar"])
    assert smooth == pytest.approx(exact, rel=1e-9)


def test_the_cvar_of_a_study_and_of_a_batch_is_the_same_tail_mean():
    """metrics.cvar, the one definition, on the host (a study's summaries) and in JAX."""
    for alpha, expected in ((0.9, 0.037), (0.75, 0.034), (0.95, 0.038)):
        assert metrics.cvar(LATE, alpha) == pytest.approx(expected, rel=1e-12)
        assert float(metrics.cvar(jnp.asarray(LATE), alpha)) == pytest.approx(expected, rel=1e-12)
    assert metrics.tail_count(20, 0.9) == 2 and metrics.tail_count(21, 0.9) == 3


@pytest.fixture(scope="module")
def late_cvar_tune(tmp_path_factory):
    """A tiny tune (tests.tiny_tuning) minimising ``late_cvar``, and its problem."""
    config = run.resolve(copy.deepcopy(tiny_tuning.CONFIG) | {"goals": {"soft": ["late_cvar"]}})
    problem = run.cached_problem(copy.deepcopy(config))
    out = tmp_path_factory.mktemp("late_cvar")
    result = run.tune(copy.deepcopy(config), out, progress=False, figures=False)
    return config, problem, result


def test_a_late_cvar_tune_reports_the_exact_tail_mean_of_its_paired_study(late_cvar_tune):
    config, problem, result = late_cvar_tune
    row = next(r for r in result["goals"] if r["goal"] == "late_cvar")
    assert row["kind"] == "soft" and row["threshold"] is None
    # the paired study's scenarios, run through the Monte Carlo engine (its own accumulator)
    settings = problem.settings
    n = config["validation"]["n_scenarios"]
    study = montecarlo.Study(
        settings.setup, settings.spec, n, config["seed"], settings.criteria, 8192, None
    )
    tuned = result.get("candidate_gains", result["gains"])
    alpha = config["goals"]["alpha"]
    for who, gains in (("book", None), ("tuned", settings.setup.gains._replace(**tuned))):
        res = study(gains)
        late = np.asarray(res.metrics["late_max_error"])[~np.asarray(res.diverged)]
        assert row[who] == pytest.approx(_worst_mean(late, alpha), rel=1e-9), who
    assert row["book_normalised"] == pytest.approx(1.0)
    assert row["tuned_normalised"] == pytest.approx(row["tuned"] / row["book"], rel=1e-12)
    assert row["met"] == (row["tuned_normalised"] <= 1.0)


# --- significant regressions, one clause at a time ------------------------------------------

BOOK = {"success_rate": 0.9, "p95_late_error": 0.02, "p95_late_error_ci": [0.019, 0.021]}
MET = [
    {
        "goal": "success",
        "kind": "hard",
        "met": True,
        "tuned": 0.9,
        "book": 0.9,
        "threshold": 0.9,
        "book_normalised": 1.0,
        "tuned_normalised": 1.0,
    }
]


def _comparison(tuned=None, success_ci=(-0.01, 0.01), n_diverged=(0, 0)):
    a = dict(BOOK, n_diverged=n_diverged[0])
    b = dict(BOOK, n_diverged=n_diverged[1]) | (tuned or {})
    mean = 0.5 * (success_ci[0] + success_ci[1])
    return {"confidence": 0.95, "a": a, "b": b, "success": {"mean": mean, "ci": list(success_ci)}}


def test_a_significantly_larger_late_error_alone_refuses_the_tuned_gains():
    worse = _comparison({"p95_late_error": 0.03}, success_ci=(-0.005, 0.02))
    assert montecarlo.significant_regression(worse)
    reasons = rejections(worse, MET)
    assert len(reasons) == 1 and "larger 95th-percentile late error" in reasons[0]
    assert "0.03 m vs 0.02 m" in reasons[0]


def test_more_divergence_alone_refuses_the_tuned_gains():
    worse = _comparison(n_diverged=(0, 2))
    assert montecarlo.significant_regression(worse)
    reasons = rejections(worse, MET)
    assert len(reasons) == 1 and "more diverged scenarios" in reasons[0] and "2 vs 0" in reasons[0]


def test_a_significantly_lower_success_alone_refuses_the_tuned_gains():
    worse = _comparison({"success_rate": 0.85}, success_ci=(-0.07, -0.03))
    assert montecarlo.significant_regression(worse)
    reasons = rejections(worse, MET)
    assert len(reasons) == 1 and "lower success rate" in reasons[0]


@pytest.mark.parametrize("late", [0.0205, 0.021, 0.015])
def test_a_late_error_within_the_books_interval_is_no_regression(late):
    same = _comparison({"p95_late_error": late}, success_ci=(-0.005, 0.02))
    assert not montecarlo.significant_regression(same)
    assert rejections(same, MET) == []


# --- the heading error across ±π --------------------------------------------------------------


def _fold(accumulate, rollout, reference):
    """``accumulate`` (a simulate accumulator) folded over a stored rollout, as simulate's
    scan does: sample 0 at init, sample k + 1 with command k at update k."""

    def step(acc, inputs):
        k, t, q, u = inputs
        return accumulate.update(acc, reference, k, t, q, u), None

    steps = rollout.u.shape[0]
    acc = accumulate.init(reference, rollout.t[0], rollout.q[0])
    inputs = (jnp.arange(steps), rollout.t[1:], rollout.q[1:], rollout.u)
    acc, _ = jax.lax.scan(step, acc, inputs)
    return accumulate.result(acc, rollout.t[1] - rollout.t[0])


@pytest.fixture(scope="module")
def parked_across_pi():
    """A robot parked at φ = −π + 0.05 against a goal at φ = π − 0.05: 0.1 rad apart."""
    t = jnp.arange(0, 2.01, 0.1)
    q = jnp.stack([jnp.zeros_like(t), jnp.zeros_like(t), jnp.full_like(t, -math.pi + 0.05)], 1)
    return Rollout(t, q, jnp.zeros((t.size - 1, 2))), Pose(0.0, 0.0, math.pi - 0.05)


def test_a_heading_across_pi_is_judged_wrapped_by_the_stored_run_metrics(parked_across_pi):
    rollout, goal = parked_across_pi
    e = metrics.errors(rollout, goal)
    np.testing.assert_allclose(np.abs(np.asarray(e.heading)), 0.1, atol=1e-12)
    m = metrics.scenario_metrics(rollout, goal, CRITERIA)
    assert float(m.final_heading_error) == pytest.approx(0.1, abs=1e-12)
    assert bool(m.success)


def test_a_heading_across_pi_is_judged_wrapped_by_the_running_totals(parked_across_pi):
    rollout, goal = parked_across_pi
    m = _fold(metrics.RunningMetrics(CRITERIA), rollout, goal)
    assert float(m.final_heading_error) == pytest.approx(0.1, abs=1e-12) and bool(m.success)
    running = dw.metrics.Running(None, ("late_error", "late_heading", "final_heading"), 1.0)
    totals = _fold(running, rollout, goal)
    assert float(totals.late_heading) == pytest.approx(0.1, abs=1e-12)
    # the tuning goals' exact success reads the same totals
    values = _goal_values(
        np.asarray([totals.late_error]), [False], 0.9, heading=np.asarray([totals.late_heading])
    )
    assert float(values["success"]) == 1.0


def test_a_circle_run_whose_heading_crosses_pi_succeeds_by_every_path():
    reference, crit = Circle(radius=1.0, rate=0.5), CRITERIA._replace(heading_tolerance=0.3)
    law = dw.controllers.make("linear_tracking")
    args = (dw.DiffDrive(), law, law.default_gains, [1.0, 0.0, math.pi / 2], reference)
    rollout = dw.simulate(*args, dt=0.05, steps=200)
    phi = np.asarray(rollout.q[:, 2])
    assert phi.max() > 3.0 and phi.min() < -3.0  # the heading goes round, wrapped, 1.6 times
    stored = metrics.scenario_metrics(rollout, reference, crit)
    in_scan = dw.simulate(*args, dt=0.05, steps=200, accumulate=metrics.RunningMetrics(crit)).value
    for m in (stored, in_scan):
        assert bool(m.success) and float(m.final_heading_error) < 0.05
    assert float(in_scan.final_heading_error) == pytest.approx(float(stored.final_heading_error))


def test_success_is_within_the_tolerance_inclusive_by_every_path():
    """A run exactly ``tolerance`` off (0.02 m: 0.02² has an exact square root here) succeeds;
    so does one exactly ``heading_tolerance`` off in the tuning goals."""
    t = jnp.arange(0, 2.01, 0.1)
    q = jnp.stack([jnp.full_like(t, 0.02), jnp.zeros_like(t), jnp.zeros_like(t)], 1)
    rollout, goal = Rollout(t, q, jnp.zeros((t.size - 1, 2))), Pose()
    assert float(metrics.errors(rollout, goal).position[-1]) == 0.02
    assert bool(metrics.scenario_metrics(rollout, goal, CRITERIA).success)
    assert bool(_fold(metrics.RunningMetrics(CRITERIA), rollout, goal).success)
    totals = _fold(dw.metrics.Running(None, ("late_error", "late_heading"), 1.0), rollout, goal)
    late, heading = np.asarray([totals.late_error]), np.asarray([totals.late_heading])
    assert float(_goal_values(late, [False], 0.9, heading=heading)["success"]) == 1.0
    outside = np.nextafter(late, 1.0)
    assert float(_goal_values(outside, [False], 0.9, heading=heading)["success"]) == 0.0
    at = np.asarray([CRITERIA.heading_tolerance])  # the heading tolerance is inclusive too
    assert float(_goal_values(late, [False], 0.9, heading=at)["success"]) == 1.0
    beyond = np.nextafter(at, 1.0)
    assert float(_goal_values(late, [False], 0.9, heading=beyond)["success"]) == 0.0


def test_an_actuator_delay_of_n_steps_applies_the_command_n_steps_late():
    law = dw.controllers.make("constant")
    gains = law.default_gains._replace(v=0.5, omega=1.0)
    for n in (1, 3):
        args = (dw.DiffDrive(), law, gains, jnp.zeros(3), Pose())
        u = np.asarray(dw.simulate(*args, dt=0.1, steps=8, actuator=dw.Actuator(delay=n)).u)
        np.testing.assert_array_equal(u[:n], 0.0)  # the queue starts empty (at rest)
        np.testing.assert_array_equal(u[n:], np.tile([0.5, 1.0], (8 - n, 1)))


def test_a_nan_error_is_divergence_and_so_is_an_error_beyond_the_bound():
    """metrics.divergence, the one definition: NaN (a NaN reference, a NaN pose) is no
    number within the bound, and the bound counts from the start's own error."""
    finite, start = jnp.asarray(True), jnp.asarray(0.5)
    assert bool(metrics.divergence(jnp.asarray(math.nan), finite, 2.0, start))
    assert bool(metrics.divergence(jnp.asarray(2.6), finite, 2.0, start))
    assert not bool(metrics.divergence(jnp.asarray(2.5), finite, 2.0, start))
    assert bool(metrics.divergence(jnp.asarray(0.1), jnp.asarray(False), 2.0, start))


def test_one_rk4_step_of_a_linear_system_is_the_fourth_order_taylor_polynomial():
    """``q̇ = λ q`` (a pytree of two leaves): one step multiplies by ``Σ_{k≤4} z^k / k!``,
    ``z = λ dt`` — every stage counts (a unicycle at constant (v, ω) cannot tell them apart)."""
    from diffwmr.integrators import euler, rk4

    lam, dt = -1.3, 0.4
    z = lam * dt
    q = (jnp.asarray(1.0), jnp.asarray([2.0, -0.5]))
    f = lambda q, u: jax.tree_util.tree_map(lambda x: lam * x, q)
    one = rk4(f, q, None, dt)
    factor = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    np.testing.assert_allclose(one[0], factor, rtol=1e-14)
    np.testing.assert_allclose(one[1], np.asarray([2.0, -0.5]) * factor, rtol=1e-14)
    np.testing.assert_allclose(euler(f, q, None, dt)[0], 1 + z, rtol=1e-14)


# --- the paired success difference -------------------------------------------------------------


def _result(success, diverged=None, **columns):
    n = len(success)
    columns = {f: np.asarray(columns.get(f, np.zeros(n)), float) for f in montecarlo.METRICS}
    diverged = np.zeros(n, bool) if diverged is None else np.asarray(diverged)
    return montecarlo.Result(n, 0, columns, np.asarray(success), diverged, CRITERIA, 0.0)


def test_a_run_ends_reversed_beyond_a_quarter_turn_off_and_a_diverged_one_is_not_counted():
    final = [0.3, 1.0, math.pi / 2, 1.6, 3.0, 3.1]  # rad; the last one diverged
    diverged = [False] * 5 + [True]
    result = _result([True] * 6, diverged, final_heading_error=final)
    assert montecarlo.headline(result)["n_reversed"] == 2


def test_the_paired_success_difference_is_b_minus_a_with_its_normal_interval():
    a = _result([True] * 30 + [False] * 10)  # 75 %
    b = _result([True] * 10 + [False] * 25 + [True] * 5)  # 37.5 %: 20 runs lost, 5 won
    diff = montecarlo.paired_comparison(a, b)["success"]
    assert (diff["rate_a"], diff["rate_b"], diff["only_a"], diff["only_b"]) == (0.75, 0.375, 20, 5)
    assert diff["mean"] == pytest.approx(-0.375, abs=1e-15)
    assert diff["mean"] == pytest.approx(diff["rate_b"] - diff["rate_a"], abs=1e-15)
    assert diff["mean"] == pytest.approx((diff["only_b"] - diff["only_a"]) / 40, abs=1e-15)
    d = np.r_[np.full(20, -1.0), np.full(5, 1.0), np.zeros(15)]
    half = statistics.NormalDist().inv_cdf(0.975) * np.std(d, ddof=1) / math.sqrt(40)
    lo, hi = diff["ci"]
    assert (lo, hi) == pytest.approx((-0.375 - half, -0.375 + half), abs=1e-12)
    assert hi < 0 and montecarlo.significance(lo, hi) == "significant"
    reversed_ = montecarlo.paired_comparison(b, a)["success"]
    assert reversed_["mean"] == pytest.approx(0.375) and reversed_["ci"][0] > 0


# --- the identification's Laplace σ ------------------------------------------------------------

TRUTH = {"r_right": 0.0306, "r_left": 0.0297, "L": 0.21, "tau": 0.12, "delay": 1}
FREE = ("r_right", "r_left", "L")


def _log(name, n, seed):
    """A noisy log of the true robot under an exciting command, sampled every 50 ms (the data
    are made with a delay of one sample, which on uneven samples is no fixed time, while the
    fit's delay is one, in seconds)."""
    rng = np.random.default_rng(seed)
    t = 0.05 * np.arange(n)
    u = np.stack([0.25 + 0.1 * np.sin(0.9 * t + seed), 1.5 * np.sin(1.3 * t + 2 * seed)], 1)
    plant, act = identified.plant("diff_drive", TRUTH, dw.DiffDrive())
    q0 = jnp.asarray([0.1 * seed, -0.2, 0.3 + 2.6 * seed])
    q = fitting.replay(plant, actuators.resolve(act), q0, jnp.asarray(u[:-1]), jnp.diff(t))
    q = np.asarray(q) + rng.normal(size=q.shape) * [2e-3, 2e-3, 4e-3]
    return fitting.Log(name, t, q, u)


def _weighted_residuals(logs, params, weights):
    """The weighted pose residuals of ``params`` ({r_right, r_left, L}; the rest as TRUTH),
    each log replayed from its first logged pose, heading differences wrapped."""
    out = []
    for log in logs:
        plant, act = identified.plant("diff_drive", {**TRUTH, **params}, dw.DiffDrive())
        q0 = jnp.asarray(log.q[0])
        u, dt = jnp.asarray(log.u[:-1]), jnp.diff(jnp.asarray(log.t))
        e = np.asarray(fitting.replay(plant, actuators.resolve(act), q0, u, dt)) - log.q
        e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
        out.append((e / weights).ravel())
    return np.concatenate(out)


KNOWN = {"tau": TRUTH["tau"], "delay": TRUTH["delay"]}


@pytest.fixture(scope="module")
def fitted():
    """Two noisy logs (the second's heading runs past π) and their fit of the wheels."""
    logs = [_log("a", 60, 0), _log("b", 45, 1)]
    assert np.asarray(logs[1].q)[:, 2].max() > math.pi + 0.2
    return logs, fitting.fit(logs, free=FREE, known=KNOWN, max_delay=1)


def test_the_laplace_sigma_is_s2_times_the_inverse_gauss_newton_hessian(fitted):
    logs, fit = fitted
    assert fit.params["delay"] == 1
    # the weights of the residuals the σ is taken from: position, position, heading noise σ
    weights = np.asarray([fit.sigma[0], fit.sigma[0], fit.sigma[1]])
    at = {name: fit.params[name] for name in FREE}
    r = _weighted_residuals(logs, at, weights)
    columns = []
    for name in FREE:  # central differences of the residuals, float64
        h = 1e-6 * at[name]
        plus = _weighted_residuals(logs, {**at, name: at[name] + h}, weights)
        minus = _weighted_residuals(logs, {**at, name: at[name] - h}, weights)
        columns.append((plus - minus) / (2 * h))
    jac = np.stack(columns, 1)
    n_samples = sum(len(log.t) for log in logs)
    s2 = np.sum(r * r) / (3 * n_samples - len(FREE))
    sigma = np.sqrt(s2 * np.diag(np.linalg.inv(jac.T @ jac)))
    got = np.asarray([fit.std_laplace[name] for name in FREE])
    np.testing.assert_allclose(got, sigma, rtol=0.01)


def test_headings_logged_wrapped_give_the_same_fit(fitted):
    """Odometry reports yaw in (−π, π]: the fit compares headings modulo 2π."""
    logs, fit = fitted
    wrap = lambda q: np.c_[q[:, :2], np.angle(np.exp(1j * q[:, 2]))]
    wrapped = [log._replace(q=wrap(log.q)) for log in logs]
    assert np.asarray(wrapped[1].q)[:, 2].max() <= math.pi
    again = fitting.fit(wrapped, free=FREE, known=KNOWN, max_delay=1)
    for name in FREE:
        assert again.params[name] == pytest.approx(fit.params[name], rel=1e-9), name
        assert again.std[name] == pytest.approx(fit.std[name], rel=1e-6), name
