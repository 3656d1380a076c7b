"""Tuning goals (tuning.goals), late metrics and the heading criterion, the conditions of an
identified robot, and the objective's judging settings."""

import math

import diffwmr_tuning.run as run
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from diffwmr_tuning import goals

from diffwmr import book, identified, metrics, montecarlo
from diffwmr.simulate import Rollout

CRITERIA = metrics.Criteria(tolerance=0.02, settle_time=1.0, heading_tolerance=0.5)


# --- the exact goal values and the score ------------------------------------------------------


def _batch(late, heading=None, diverged=None):
    late = np.asarray(late, float)
    n = late.size
    q = np.zeros((n, len(goals.QUANTITIES)))
    q[:, goals.QUANTITIES.index("late_error")] = late
    if heading is not None:
        q[:, goals.QUANTITIES.index("late_heading")] = heading
    d = np.zeros(n, bool) if diverged is None else np.asarray(diverged)
    return jnp.asarray(q), jnp.asarray(d)


def _values(late, heading=None, diverged=None, g=None, temperature=None):
    from diffwmr_tuning.objectives import Objective

    g = goals.Goals() if g is None else g
    q, d = _batch(late, heading, diverged)
    return goals.raw_values(g, Objective(), CRITERIA, q, d, temperature)


def test_the_exact_values_are_the_rates_and_percentiles_a_study_reports():
    late = np.linspace(0.0, 0.04, 21)  # 11 of 21 within 2 cm
    heading = np.where(np.arange(21) == 0, 3.0, 0.0)  # the first one reversed
    v = _values(late, heading, diverged=np.arange(21) == 20)
    assert float(v["success"]) == pytest.approx(10 / 21)
    assert float(v["diverged"]) == pytest.approx(1 / 21)
    # a diverged run counts as infinitely far: the study's percentile of the same column
    worst = np.where(np.arange(21) == 20, np.inf, late)
    assert float(v["late_p95"]) == montecarlo.quantile_ci(worst, 0.95)[0] == late[19]


def test_the_rockafellar_uryasev_cvar_is_the_tail_mean():
    x = jnp.asarray(np.random.default_rng(0).normal(size=200))
    exact = float(metrics.cvar(np.asarray(x), 0.9))  # mean of the worst 20
    ru = float(goals._cvar_ru(x, 0.9, jnp.ones(200, bool)))
    assert ru == pytest.approx(exact, rel=0.02)
    assert ru >= float(np.quantile(np.asarray(x), 0.9))


def test_a_violated_hard_goal_scores_above_every_feasible_design():
    g = goals.Goals(success=0.9, soft=("late_p95",))
    book = {k: float(v) for k, v in _values([0.01] * 10, g=g).items()}
    feasible = goals.normalised(g, _values([0.01] * 9 + [0.019], g=g), book, 10)
    infeasible = goals.normalised(g, _values([0.001] * 8 + [0.03, 0.03], g=g), book, 10)
    assert float(infeasible[0]["success"]) > 1 >= float(feasible[0]["success"])
    assert float(goals.score(*infeasible)) > 1 > float(goals.score(*feasible))
    decoded = goals.decode(goals.score(*feasible))
    assert decoded["feasible"] and decoded["max_soft"] == pytest.approx(
        float(feasible[1]["late_p95"]), rel=1e-12
    )


def test_a_zero_threshold_reads_as_half_a_scenario():
    g = goals.Goals(success=None, diverged=0.0, soft=("ise",))
    book = {k: float(v) for k, v in _values([0.01] * 10, g=g).items()}
    one = goals.normalised(g, _values([0.01] * 10, diverged=np.arange(10) == 3, g=g), book, 10)
    assert float(one[0]["diverged"]) == pytest.approx(2.0)


def test_the_success_surrogate_tends_to_the_rate_as_the_temperature_falls():
    late = np.random.default_rng(1).uniform(0, 0.04, 400)
    exact = float(_values(late)["success"])
    smooth = [float(_values(late, temperature=t)["success"]) for t in (2e-3, 2e-4, 2e-5)]
    errors = [abs(s - exact) for s in smooth]
    assert errors[2] < errors[0] and max(errors[1:]) < 0.005


def test_the_temperature_anneals_from_half_the_tolerance_to_a_twentieth():
    assert float(goals.temperature(0.02, 0, 50)) == pytest.approx(0.01)
    assert float(goals.temperature(0.02, 50, 50)) == pytest.approx(0.001)
    assert float(goals.temperature(0.02, 25, 50)) == pytest.approx(0.01 / math.sqrt(10))


def test_the_table_marks_an_impossible_goal_unmet():
    g = goals.Goals(success=1.0, late_p95=1e-6, soft=("late_p95",))
    values = {k: float(v) for k, v in _values(np.linspace(0, 0.03, 20), g=g).items()}
    rows = {r["goal"]: r for r in goals.table(g, values, values, 20) if r["kind"] == "hard"}
    assert not rows["success"]["met"] and not rows["late_p95"]["met"]
    assert rows["diverged"]["met"]


# --- the surrogate's gradient ------------------------------------------------------------------

SURROGATE_CONFIG = {
    "scenarios": {"n_train": 3, "n_validation": 2, "delay": [1, 1]},
    "goals": {"soft": ["success"], "success": 0.5},
    "criteria": {"tolerance": 0.05, "settle_time": 3.0},
    "tuner": {"gradient": {"steps": 10}},
}


@pytest.fixture(scope="module")
def small_problem():
    config = run.resolve(SURROGATE_CONFIG)
    return run.build(config)


def test_the_surrogate_gradient_matches_central_differences(small_problem, fd):
    problem = small_problem
    param = problem.param
    theta = param.theta(param.template) + jnp.asarray([0.05, -0.1])
    loss = lambda th: problem.surrogate(param.gains(th), 3)
    grad = np.asarray(jax.jit(jax.grad(loss))(theta))
    numeric = fd(lambda th: float(loss(jnp.asarray(th))), np.asarray(theta), h=1e-5)
    assert np.all(np.isfinite(grad)) and np.any(grad != 0)
    np.testing.assert_allclose(grad, numeric, rtol=1e-4, atol=1e-8)


# --- late metrics and reverse tracking -------------------------------------------------------


def _parked(heading_offset):
    """A run that sits on a standing reference (the origin facing +x) with a heading error."""
    from diffwmr.references import Pose

    t = jnp.arange(0, 2.01, 0.1)
    q = jnp.stack([jnp.zeros_like(t), jnp.zeros_like(t), jnp.full_like(t, heading_offset)], 1)
    rollout = Rollout(t, q, jnp.zeros((t.size - 1, 2)))
    return rollout, Pose(0.0, 0.0, 0.0)


def test_a_run_facing_backwards_is_no_success_unless_the_heading_is_not_judged():
    rollout, reference = _parked(math.pi)
    assert not bool(metrics.scenario_metrics(rollout, reference, CRITERIA).success)
    unjudged = CRITERIA._replace(heading_tolerance=math.inf)
    assert bool(metrics.scenario_metrics(rollout, reference, unjudged).success)
    forward, _ = _parked(0.3)
    assert bool(metrics.scenario_metrics(forward, reference, CRITERIA).success)


def test_the_late_errors_count_from_the_settle_time_on():
    from diffwmr.references import Pose

    t = jnp.arange(0, 2.01, 0.5)  # 0, 0.5, 1, 1.5, 2
    x = jnp.asarray([1.0, 0.5, 0.03, 0.01, 0.02])
    q = jnp.stack([x, jnp.zeros_like(t), jnp.zeros_like(t)], 1)
    m = metrics.scenario_metrics(Rollout(t, q, jnp.zeros((4, 2))), Pose(0.0, 0.0, 0.0), CRITERIA)
    assert float(m.late_max_error) == pytest.approx(0.03)
    assert float(m.late_rms_error) == pytest.approx(math.sqrt((0.03**2 + 0.01**2 + 0.02**2) / 3))
    assert float(m.max_error) == pytest.approx(1.0)


@pytest.mark.parametrize("heading_tolerance", [0.5, None])
def test_feedback_linearisation_tracking_in_reverse_is_counted_and_fails(heading_tolerance):
    from diffwmr import config as cfg

    setup = book.example("3.8")
    spec = cfg.scenario_spec(cfg.resolve({}, cfg.SCENARIOS), setup)
    criteria = metrics.Criteria(heading_tolerance=heading_tolerance)
    result = montecarlo.run(setup, spec, n=48, seed=0, criteria=criteria)
    head = montecarlo.headline(result)
    reversed_ = np.asarray(result.metrics["final_heading_error"]) > metrics.REVERSED_HEADING
    assert head["n_reversed"] == int(np.sum(reversed_ & ~np.asarray(result.diverged))) > 0
    success = np.asarray(result.success)
    if heading_tolerance is None:
        assert np.any(success & reversed_)  # without the heading, reverse tracking "succeeds"
    else:
        assert not np.any(success & reversed_)


# --- the conditions of an identified robot ----------------------------------------------------


def _model_json(delay=1, sample_time=0.05):
    return {
        "model": "diff_drive",
        "params": {"r_right": 0.0508, "r_left": 0.0493, "L": 0.309, "tau": 0.06, "delay": delay},
        "std": {"r_right": 3e-6, "r_left": 3e-6, "L": 1.4e-5, "tau": 1e-4},
        "nominal": {"L": 0.3, "r": 0.05},
        "logs": [{"name": "a", "samples": 201, "duration": 200 * sample_time}],
    }


def test_the_identified_delay_is_converted_to_the_set_ups_steps():
    plant = identified.from_dict(_model_json(delay=2, sample_time=0.05))
    assert plant.sample_time == pytest.approx(0.05)
    assert identified.delay_steps(plant, 0.033) == 3  # 0.1 s in 33 ms steps
    setup = identified.apply(book.example("3.9"), plant)
    assert setup.options["actuator"].delay == 3


def test_tune_and_montecarlo_share_the_identified_robots_conditions():
    from diffwmr_tuning import config as tuning_config

    from diffwmr.montecarlo import config as mc_config

    model = _model_json()
    tuned = tuning_config.with_model(tuning_config.load_config(), model, 3.0)
    settings = run.prepare(tuned)
    study = mc_config.study_from_config({}, model=identified.from_dict(model), mismatch_from_std=3)
    assert settings.spec == study.spec
    # the exact integrator (the default): one 50 ms sample is 0.05 s, fractional steps
    assert settings.spec.delay_time == pytest.approx((0.05, 0.05))
    assert settings.spec.delay == (0, 0)
    assert settings.spec.mismatch["L"] == pytest.approx(identified.MISMATCH_FLOOR)
    rk4 = tuning_config.resolve({**tuning_config.load_config(), "setup": {"integrator": "rk4"}})
    tuned = tuning_config.with_model(rk4, model, 3.0)
    assert tuned["scenarios"]["delay"] == [2, 2]  # one 50 ms sample → 2 steps of 33 ms


# --- the objective judges what the criteria judge ---------------------------------------------


def test_an_objective_settle_time_other_than_the_criterias_is_refused():
    with pytest.raises(ValueError, match="objective.settle_time = 8.0 differs from criteria"):
        run.prepare(run.resolve({"objective": {"settle_time": 8.0}}))
    config = run.resolve({"criteria": {"settle_time": 8.0}})
    assert run.prepare(config).objective.settle_time == 8.0
    with pytest.raises(ValueError, match="settle_time must be at most the run's duration"):
        run.prepare(run.resolve({"criteria": {"settle_time": 1e6}}))


@pytest.mark.parametrize(
    "table, message",
    [
        ({"success": 1.5}, "goals.success must be"),
        ({"success": "always"}, "goals.success must be"),
        ({"soft": ["speed"]}, "goals.soft must be"),
        ({"soft": []}, "goals.soft must be"),
        ({"late_p95": -1.0}, "goals.late_p95 must be"),
    ],
)
def test_bad_goals_are_refused_naming_the_key(table, message):
    with pytest.raises(ValueError, match=message):
        run.prepare(run.resolve({"goals": table}))


def test_an_unmet_hard_goal_or_a_significant_regression_rejects_the_tuned_gains():
    from diffwmr_tuning.report import rejections

    head = {
        "success_rate": 0.9,
        "p95_late_error": 0.02,
        "p95_late_error_ci": [0.019, 0.021],
        "n_diverged": 0,
    }
    comparison = {
        "confidence": 0.95,
        "a": head,
        "b": dict(head),
        "success": {"mean": 0.0, "ci": [-0.01, 0.01]},
    }
    met = [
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
    assert rejections(comparison, met) == []
    unmet = [dict(met[0], met=False, tuned=0.89, tuned_normalised=1.1)]
    assert "hard goal success not met" in rejections(comparison, unmet)[0]
    # a hard goal the book misses too: refused only when the tuned gains miss it by more
    diverged = dict(met[0], goal="diverged", threshold=0.0, met=False, book_normalised=3.0)
    assert rejections(comparison, [dict(diverged, tuned_normalised=2.0)]) == []
    assert rejections(comparison, [dict(diverged, tuned_normalised=3.0)]) == []
    assert "hard goal diverged" in rejections(comparison, [dict(diverged, tuned_normalised=4.0)])[0]
    worse = dict(
        comparison,
        b=dict(head, p95_late_error=0.03, success_rate=0.85),
        success={"mean": -0.05, "ci": [-0.07, -0.03]},
    )
    reasons = rejections(worse, met)
    assert any("lower success rate" in r for r in reasons)
    assert any("late error" in r for r in reasons)


def test_the_first_candidate_that_passes_the_paired_check_is_returned():
    from diffwmr_tuning.run import first_passing

    row = lambda met: {
        "goal": "diverged",
        "kind": "hard",
        "met": met,
        "tuned": 0.0 if met else 0.01,
        "book": 0.0,
        "threshold": 0.0,
        "book_normalised": 1.0,
        "tuned_normalised": 1.0 if met else 2.0,
    }
    passes = {"a": False, "b": True, "c": True}
    check = lambda design: (None, [row(passes[design])])
    reasons = []
    checked, passed = first_passing([("a", 3), ("b", None), ("c", 7)], check, reasons)
    assert passed and [c[:2] for c in checked] == [("a", 3), ("b", None)]
    assert len(reasons) == 1 and reasons[0].startswith("candidate 1 (iteration 3): hard goal")
    reasons = []
    checked, passed = first_passing([("a", 3)], check, reasons)
    assert not passed and len(checked) == 1 and reasons
    assert first_passing([], check, []) == ([], False)


def test_each_law_names_the_book_example_it_runs_in():
    for law, number in book.LAW_EXAMPLES.items():
        assert book.example(number).controller.name == law


def test_tune_controller_picks_its_book_set_up_or_refuses_in_one_line(capsys):
    import diffwmr_cli as cli
    from diffwmr_cli.commands import tune

    assert tune._book_example("nonlinear_tracking") == "3.10"
    code = cli.main(["tune", "--controller", "orientation_pi", "--out", "unused"])
    assert code == 2
    assert "no book set-up of its own; give --example" in capsys.readouterr().err
