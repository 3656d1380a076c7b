"""Tuning building blocks: parametrisations, swarm, gradient tuner, guarded objectives."""

import math
import textwrap
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book, scenarios
from diffwmr.controllers.tracking import FeedbackLinearizationGains, TrackingGains
from tuning import gradient, objectives, parametrize, pso

# --- parametrisations -----------------------------------------------------------------------


class G(NamedTuple):
    a: float = 2.0
    b: float = 0.5
    c: float = -1.0
    d: float = 3.0


FREE = {
    "a": (0.1, 10.0, "log"),
    "b": (0.0, 1.0),
    "c": None,
    "d": {"lo": 1.0},
}


def test_theta_round_trip_and_every_theta_is_admissible():
    p = parametrize.parametrize(G(), FREE)
    theta = p.theta(G())
    np.testing.assert_allclose(jnp.stack(list(p.gains(theta))), [2.0, 0.5, -1.0, 3.0], rtol=1e-12)
    wild = jax.random.normal(jax.random.key(0), (200, 4)) * 30.0
    g = jax.jit(jax.vmap(p.gains))(wild)
    assert bool(jnp.all((g.a >= 0.1) & (g.a <= 10.0) & (g.b >= 0) & (g.b <= 1) & (g.d >= 1.0)))
    grads = jax.jit(jax.vmap(jax.grad(lambda t: sum(p.gains(t)))))(wild)
    assert bool(jnp.all(jnp.isfinite(grads)))


def test_fixed_fields_stay_and_box_round_trip():
    p = parametrize.parametrize(G(), {"a": (0.1, 10.0, "log"), "b": (0.0, 1.0)})
    g = p.gains(jnp.zeros(2))
    assert (g.c, g.d) == (-1.0, 3.0)
    np.testing.assert_allclose(g.a, 1.0, rtol=1e-12)  # σ(0) = ½: the geometric middle
    lower, upper = p.box_bounds
    np.testing.assert_allclose(lower, [math.log(0.1), 0.0])
    np.testing.assert_allclose(upper, [math.log(10.0), 1.0])
    box = p.box(G())
    np.testing.assert_allclose(p.gains_from_box(box).a, 2.0, rtol=1e-12)
    np.testing.assert_allclose(p.theta_of_box(p.box_of_theta(jnp.array([0.3, -2.0]))), [0.3, -2.0])


@pytest.mark.parametrize(
    "free, message",
    [
        ({"x": (0, 1)}, "not a field"),
        ({"a": (5.0, 1.0)}, "lo < hi"),
        ({"a": (0.0, 10.0, "log")}, "log scale needs lo > 0"),
        ({"a": (3.0, 10.0)}, "outside its bounds"),
        ({"a": {"lo": 1.0, "top": 3.0}}, "unknown keys"),
        ({"a": (0.1, 10.0, "cubic")}, "scale must be one of"),
        ({}, "at least one free gain"),
    ],
)
def test_bad_free_gains_are_refused(free, message):
    with pytest.raises(ValueError, match=message):
        parametrize.parametrize(G(), free)


def test_infinite_bounds_are_refused_for_the_swarm():
    with pytest.raises(ValueError, match="gain c needs finite bounds"):
        _ = parametrize.parametrize(G(), {"c": None}).box_bounds


@pytest.mark.parametrize("by", parametrize.POLE_DESIGNS)
def test_pole_designs_start_at_the_books_poles(by):
    p = parametrize.poles(FeedbackLinearizationGains, by)
    g = p.gains(p.theta(p.template))
    np.testing.assert_allclose([g.k1, g.k2, g.k3, g.k4], [5.0, 4.0, 5.0, 4.0], rtol=1e-9)
    # any design is a stable double integrator: k1, k2 > 0
    n_free = len(p.names)
    wild = jax.vmap(p.gains)(3.0 * jax.random.normal(jax.random.key(1), (100, n_free)))
    assert bool(jnp.all((wild.k1 > 0) & (wild.k2 > 0) & (wild.k3 > 0) & (wild.k4 > 0)))


# --- particle swarm -------------------------------------------------------------------------

C = jnp.array([0.3, -1.2, 2.0])
W = jnp.array([1.0, 3.0, 0.5])


def quadratic(x):
    return jnp.sum(W * (x - C) ** 2)


def test_swarm_finds_the_optimum_of_a_quadratic():
    x, f, history = pso.minimize(
        jax.vmap(quadratic), -3 * jnp.ones(3), 3 * jnp.ones(3), jax.random.key(0), 120, 24
    )
    np.testing.assert_allclose(x, C, atol=1e-4)
    assert float(f) < 1e-7
    assert bool(jnp.all(jnp.diff(history) <= 0))


def rastrigin(x):
    return 10 * x.shape[-1] + jnp.sum(x**2 - 10 * jnp.cos(2 * jnp.pi * x))


@pytest.mark.parametrize("boundary", pso.BOUNDARIES)
def test_swarm_keeps_its_bests_and_its_box(boundary):
    lower, upper = jnp.array([-1.0, 0.5]), jnp.array([2.0, 4.0])
    swarm = pso.pso(10, lower, upper, boundary)
    params = pso.PSOParams(inertia=1.1, max_speed=2.0)  # wild: many particles hit the walls
    state = swarm.init(jax.random.key(3), params)
    fitness = jax.vmap(rastrigin)
    ask, tell = jax.jit(swarm.ask), jax.jit(swarm.tell)
    best, personal = [], []
    for k in range(40):
        x, state = ask(jax.random.key(k), state, params)
        assert bool(jnp.all((x >= lower) & (x <= upper)))
        f = fitness(x)
        f = jnp.where(jnp.arange(10) == k % 10, jnp.nan, f)  # a NaN fitness must not become best
        state = tell(x, f, state, params)
        best.append(float(state.global_fitness))
        personal.append(np.asarray(state.best_fitness))
        seen = jnp.isfinite(state.best_fitness)
        np.testing.assert_allclose(fitness(state.best_position)[seen], state.best_fitness[seen])
    assert np.all(np.diff(best) <= 0)
    assert np.all(np.diff(np.stack(personal), axis=0) <= 0)
    assert best[-1] == min(np.min(p) for p in personal)


def test_swarm_is_never_worse_than_a_placed_start():
    lower, upper = -5 * jnp.ones(3), 5 * jnp.ones(3)
    swarm = pso.pso(4, lower, upper)
    params = pso.PSOParams()
    start = C + 1e-3  # nearly optimal: random particles will not beat it in 3 generations
    state = pso.place(swarm.init(jax.random.key(0), params), start[None])
    run = jax.jit(lambda s: pso.run(swarm, params, jax.vmap(quadratic), jax.random.key(1), s, 3))
    state, _ = run(state)
    assert float(state.global_fitness) <= float(quadratic(start))


def test_swarm_run_in_chunks_equals_one_piece():
    swarm = pso.pso(6, -jnp.ones(2), jnp.ones(2))
    params, key = pso.PSOParams(), jax.random.key(5)
    s0 = swarm.init(jax.random.key(4), params)
    fit = jax.vmap(rastrigin)
    whole, _ = pso.run(swarm, params, fit, key, s0, 7)
    part, _ = pso.run(swarm, params, fit, key, s0, 3)
    part, _ = pso.run(swarm, params, fit, key, part, 4)
    for a, b in zip(whole, part):
        np.testing.assert_array_equal(a, b)


# --- gradient tuner -------------------------------------------------------------------------


def test_gradient_tuner_finds_the_optimum_of_a_quadratic():
    settings = gradient.GradientSettings(steps=400, learning_rate=0.1, chunk=50)
    theta, value, losses = gradient.minimize(quadratic, jnp.zeros(3), settings)
    np.testing.assert_allclose(theta, C, atol=1e-6)
    assert float(value) < 1e-10 and losses.shape == (400,)


def test_gradient_tuner_is_never_worse_than_its_start():
    # a far too large step: Adam overshoots the optimum the start is near
    settings = gradient.GradientSettings(steps=20, learning_rate=5.0, clip_norm=100.0, chunk=5)
    start = C + 1e-4
    theta, value, _ = gradient.minimize(quadratic, start, settings)
    assert float(value) <= float(quadratic(start)) and float(quadratic(theta)) == float(value)
    # early stopping on a validation loss that only gets worse: the start is returned
    val = lambda th: jnp.sum((th - C - 2.0) ** 2)  # noqa: E731
    settings = settings._replace(learning_rate=0.1, patience=2)
    calls = []
    theta, value, losses = gradient.minimize(
        quadratic, C + 1.0, settings, val, callback=lambda s, c: calls.append(c)
    )
    np.testing.assert_array_equal(theta, C + 1.0)
    assert len(calls) == 2 and losses.shape == (10,)  # stopped after `patience` chunks


def test_gradient_settings_are_checked():
    with pytest.raises(ValueError, match="learning_rate"):
        gradient.gradient_tuner(quadratic, gradient.GradientSettings(learning_rate=0.0))
    with pytest.raises(ValueError, match="chunk"):
        gradient.gradient_tuner(quadratic, gradient.GradientSettings(chunk=0))


# --- objectives -----------------------------------------------------------------------------


def test_aggregates_have_their_closed_forms():
    costs = jnp.arange(1.0, 11.0)
    assert float(objectives.aggregate(costs, "mean")) == 5.5
    assert float(objectives.aggregate(costs, "worst")) == 10.0
    assert float(objectives.aggregate(costs, "cvar", 0.8)) == 9.5  # mean of the worst 2
    assert float(objectives.aggregate(costs, "cvar", 0.0)) == 5.5
    grad = jax.grad(lambda c: objectives.aggregate(c, "cvar", 0.7))(costs)
    np.testing.assert_allclose(grad, [0] * 7 + [1 / 3] * 3)
    stats = objectives.summary(
        costs, jnp.zeros(10, bool), objectives.Objective(aggregate="cvar", alpha=0.8)
    )
    assert stats["cvar"] == 9.5 and stats["mean"] == 5.5 and stats["n_diverged"] == 0
    # with flags: the aggregates of the regular scenarios only
    flags = costs > 8.0
    assert float(objectives.aggregate(costs, "mean", where=~flags)) == 4.5
    assert float(objectives.aggregate(costs, "worst", where=~flags)) == 8.0
    assert float(objectives.aggregate(costs, "cvar", 0.75, where=~flags)) == 7.5  # worst 2 of 8
    stats = objectives.summary(costs, flags, objectives.Objective())
    assert stats["n_diverged"] == 2 and stats["worst"] == 8.0


def short_setup(steps=150):
    """Example 3.9, its first 5 s: fast enough for gradient checks."""
    return book.example("3.9")._replace(steps=steps)


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_divergent_scenarios_are_flagged_with_zero_finite_gradient(mode):
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3)), setup, 0, 4)
    objective = objectives.Objective()
    costs = objectives.batch_costs(setup, objective, gradient=mode)
    total = lambda g: jnp.sum(costs(g, batch)[0])  # noqa: E731
    # K_x Ts ≫ 2: the discrete loop explodes to inf/NaN within the horizon
    wild = TrackingGains(zeta=jnp.asarray(400.0), g=jnp.asarray(85.0))
    value, grad = jax.jit(jax.value_and_grad(total))(wild)
    assert bool(jnp.all(costs(wild, batch)[1]))  # every scenario flagged from the rollout
    assert float(value) == 0.0 and float(grad.zeta) == 0.0 and float(grad.g) == 0.0
    # escaping the bound (1 mm beyond a start's own error) counts as divergence too: the
    # score counts it first
    tight = objective._replace(bound=1e-3)
    flags = objectives.batch_costs(setup, tight, gradient=mode)(setup.gains, batch)[1]
    J = jax.jit(objectives.objective_fn(setup, tight, batch))
    assert 0 < int(jnp.sum(flags)) == objectives.decode(J(setup.gains))[0]


def test_more_divergence_never_scores_better_whatever_the_weights():
    """A hostile trial: with a large effort weight, gains that diverge everywhere cost a
    fixed 1e3 each, less than the book gains' finite 18083 — and were reported as an
    improvement. The score counts the diverged scenarios first."""
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3)), setup, 0, 4)
    heavy = objectives.Objective(effort=1000.0)
    J = jax.jit(objectives.objective_fn(setup, heavy, batch))
    wild = TrackingGains(zeta=jnp.asarray(400.0), g=jnp.asarray(85.0))
    book_n, book_cost = objectives.decode(J(setup.gains))
    assert book_n == 0 and book_cost > 1e3  # a finite cost above the old fixed penalty
    assert objectives.decode(J(wild))[0] == 4
    assert float(J(wild)) > float(J(setup.gains))
    # one diverged scenario more always outweighs any finite cost, and decode inverts score
    costs = jnp.array([1e9, 1.0, 2.0])
    worse = objectives.score(costs, jnp.array([False, True, False]))
    better = objectives.score(costs, jnp.array([False, False, False]))
    assert float(worse) > float(better)
    n, cost = objectives.decode(worse)
    assert n == 1 and cost == pytest.approx((1e9 + 2.0) / 2, rel=1e-6)


@pytest.mark.parametrize("mode", objectives.GRADIENT_MODES)
def test_objective_gradient_matches_finite_differences(fd, mode):
    setup = short_setup(100)
    spec = scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3))
    batch = scenarios.sample(spec, setup, 1, 3)
    objective = objectives.Objective(ise_heading=0.1, itae_position=0.1, smoothness=1e-4)
    p = parametrize.parametrize(setup.gains, {"zeta": (0.1, 10.0, "log"), "g": (1.0, 1e3, "log")})
    J_mode = objectives.objective_fn(setup, objective, batch, gradient=mode)
    J = jax.jit(lambda th: J_mode(p.gains(th)))
    theta = p.theta(setup.gains)
    np.testing.assert_allclose(jax.grad(J)(theta), fd(J, theta), rtol=1e-5)


def test_forward_and_reverse_gradients_agree_with_a_partly_divergent_batch():
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3)), setup, 2, 6)
    # a bound that some perturbed starts escape (3 of 6 go 3 mm beyond their own start
    # error): costs mix penalties and regular values
    objective = objectives.Objective(ise_heading=0.1, smoothness=1e-4, bound=0.003)
    grads = {}
    for mode in ("forward", "reverse"):
        costs = objectives.batch_costs(setup, objective, mode)
        total = lambda g, costs=costs: jnp.sum(costs(g, batch)[0])  # noqa: E731
        value, grads[mode] = jax.jit(jax.value_and_grad(total))(setup.gains)
        assert 0 < int(jnp.sum(costs(setup.gains, batch)[1])) < 6 and float(value) > 0
    for leaf_f, leaf_r in zip(grads["forward"], grads["reverse"]):
        assert float(leaf_f) != 0.0
        np.testing.assert_allclose(leaf_f, leaf_r, rtol=1e-10)


def test_auto_gradient_is_forward_mode_for_few_float_gains_only():
    few = TrackingGains(zeta=jnp.asarray(0.9), g=jnp.asarray(85.0))
    many = {"w": jnp.zeros(objectives.FORWARD_MODE_MAX_GAINS + 1)}
    assert objectives._forward_mode("auto", few)
    assert not objectives._forward_mode("auto", many)
    assert not objectives._forward_mode("auto", {"n": jnp.asarray(3)})
    assert objectives._forward_mode("forward", many)
    assert not objectives._forward_mode("reverse", few)
    with pytest.raises(ValueError, match="gradient must be one of"):
        objectives.scenario_cost(short_setup(), objectives.Objective(), gradient="adjoint")


def test_scenario_sets_are_disjoint_and_fixed_by_the_seed():
    setup = short_setup()
    spec = scenarios.ScenarioSpec(q0_box=(0.3, 0.3, 0.6))
    a = objectives.split(spec, setup, 3, 5, 4)
    b = objectives.split(spec, setup, 3, 5, 4)
    np.testing.assert_array_equal(a.train.q0, b.train.q0)
    start = objectives.TUNING_INDICES + 5  # disjoint from a study's scenarios 0, 1, …
    np.testing.assert_array_equal(a.validation.q0, scenarios.sample(spec, setup, 3, 4, start).q0)
    assert a.train.q0.shape == (5, 3) and a.validation.q0.shape == (4, 3)
    assert not np.any(np.all(np.isclose(a.train.q0[:, None], a.validation.q0[None]), -1))


def test_gradient_tuner_lowers_a_real_tracking_cost():
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.3, 0.3, 0.6)), setup, 0, 16)
    J = objectives.objective_fn(setup, objectives.Objective(), batch)
    p = parametrize.parametrize(setup.gains, {"zeta": (0.1, 10.0, "log"), "g": (1.0, 1e3, "log")})
    loss = jax.jit(lambda th: J(p.gains(th)))
    theta0 = p.theta(setup.gains)
    settings = gradient.GradientSettings(steps=10, learning_rate=0.1, chunk=10)
    theta, value, losses = gradient.minimize(loss, theta0, settings)
    start = float(loss(theta0))
    assert float(value) < 0.8 * start and float(losses[0]) == pytest.approx(start)


def test_limit_violation_has_its_closed_form():
    from diffwmr import Rollout, metrics

    u = jnp.array([[1.0, 0.0], [2.0, -3.0], [0.5, 0.5]])
    r = Rollout(t=jnp.arange(4) * 0.5, q=jnp.zeros((4, 3)), u=u)
    # |2| − 1.5 = 0.5 on v, |−3| − 1 = 2 on ω, over one step of 0.5 s
    assert float(metrics.violation(r, (1.5, 1.0))) == pytest.approx((0.5**2 + 2.0**2) * 0.5)
    with pytest.raises(ValueError, match="needs u_max"):
        objectives.check_objective(objectives.Objective(limit=1.0))


def test_costs_are_measured_against_the_scenarios_own_reference():
    from diffwmr import metrics

    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(reference={"x0": 0.3}), setup, 0, 2)
    costs, _ = jax.jit(objectives.batch_costs(setup, objectives.Objective()))(setup.gains, batch)
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    r = scenarios.simulate_scenario(setup, setup.gains, one)
    np.testing.assert_allclose(costs[0], metrics.ise(r, one.reference), rtol=1e-10)
    assert abs(float(metrics.ise(r, setup.reference)) - float(costs[0])) > 1e-3


SHARDED_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.device_count() == 2, jax.devices()
    from tests.test_tuning import sharded_problem
    value, grad = sharded_problem()
    np.save(OUT, np.array([value, *grad]))
    """
)


def sharded_problem(devices=None):
    """Value and gradient of an objective over 7 scenarios (uneven over 2 devices)."""
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3)), setup, 3, 7)
    objective = objectives.Objective(ise_heading=0.1, aggregate="cvar", alpha=0.6)
    J = objectives.objective_fn(setup, objective, batch, devices=devices)
    value, grad = jax.jit(jax.value_and_grad(J))(setup.gains)
    return float(value), [float(g) for g in grad]


def test_objective_sharded_over_two_devices_equals_one(tmp_path, on_cpu_devices):
    out = tmp_path / "two.npy"
    on_cpu_devices(SHARDED_SCRIPT.replace("OUT", repr(str(out))), 2)
    value, grad = sharded_problem(devices=jax.devices()[:1])
    np.testing.assert_allclose(np.load(out), [value, *grad], rtol=1e-12)
