"""Per-scenario metrics: closed forms on hand-made rollouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import metrics
from diffwmr.metrics import Criteria
from diffwmr.references import Pose
from diffwmr.simulate import Rollout

GOAL = Pose(0.0, 0.0, 0.0)
DT = 0.5


def _rollout(x, heading=None, u=None):
    """A rollout along the x axis with position error |x| to the goal at the origin."""
    x = jnp.asarray(x, float)
    n = x.shape[0]
    heading = jnp.zeros(n) if heading is None else jnp.asarray(heading, float)
    q = jnp.stack([x, jnp.zeros(n), heading], axis=-1)
    u = jnp.zeros((n - 1, 2)) if u is None else jnp.asarray(u, float)
    return Rollout(jnp.arange(n) * DT, q, u)


def test_errors_rms_max_final_closed_form():
    r = _rollout([3.0, -4.0, 0.0, 1.0], heading=[0.0, 0.0, 0.0, -0.25])
    np.testing.assert_allclose(metrics.rms_error(r, GOAL), np.sqrt((9 + 16 + 0 + 1) / 4))
    np.testing.assert_allclose(metrics.max_error(r, GOAL), 4.0)
    pos, head = metrics.final_pose_error(r, GOAL)
    np.testing.assert_allclose([pos, head], [1.0, 0.25])


def test_errors_of_stored_rollouts_run_one_compiled_program_per_shape():
    """Called outside jit, the errors are one program (compiled once for a rollout's shape and
    its reference's type), not one per primitive."""
    first = metrics.errors(_rollout([3.0, -4.0, 0.0, 1.0]), GOAL)
    compiled = metrics.errors._cache_size()
    again = metrics.errors(_rollout([1.0, 2.0, 0.5, 0.0]), Pose(1.0, 0.0, 0.3))
    assert metrics.errors._cache_size() == compiled  # new values and goal: nothing compiled
    np.testing.assert_allclose(first.position, [3.0, 4.0, 0.0, 1.0])
    np.testing.assert_allclose(again.position, [0.0, 1.0, 0.5, 1.0])
    np.testing.assert_allclose(again.heading, 0.3)


@pytest.mark.parametrize(
    "x, expected",
    [
        ([0.5, 0.3, 0.01, 0.2, 0.01, 0.0], 4 * DT),  # last excursion at k = 3
        ([0.01, 0.0, 0.02], 0.0),  # always inside
        ([0.5, 0.0, 0.0, 0.3], np.inf),  # outside at the end: never settled
        ([0.5, np.nan, 0.0], 2 * DT),  # a non-finite error counts as outside
    ],
)
def test_settling_time(x, expected):
    assert float(metrics.settling_time(_rollout(x), GOAL, 0.05)) == expected


def test_saturation_time_counts_steps_with_any_channel_at_its_limit():
    u = [[1.0, 0.0], [0.5, -2.0], [0.2, 0.1], [-1.0, 2.0], [0.3, 1.99]]
    r = _rollout(np.zeros(6), u=u)
    assert float(metrics.saturation_time(r, (1.0, 2.0))) == 3 * DT
    assert float(metrics.saturation_time(r, (np.inf, 2.0))) == 2 * DT


def test_success_needs_the_tolerance_from_the_settle_time_on():
    r = _rollout([0.5, 0.3, 0.04, 0.01, 0.03], heading=[0, 0, 0, 0, 0.2])
    at = lambda **kw: bool(metrics.scenario_metrics(r, GOAL, Criteria(**kw)).success)
    assert at(tolerance=0.05, settle_time=2 * DT)
    assert not at(tolerance=0.05, settle_time=1 * DT)
    assert not at(tolerance=0.035, settle_time=2 * DT)
    assert not at(tolerance=0.05, settle_time=2 * DT, heading_tolerance=0.1)
    assert at(tolerance=0.05, settle_time=2 * DT, heading_tolerance=0.3)


def test_divergence_is_a_failure():
    crit = Criteria(tolerance=0.1, settle_time=0.0, bound=2.0)
    ok = metrics.scenario_metrics(_rollout([0.05, 0.0, 0.01]), GOAL, crit)
    assert bool(ok.success) and not bool(ok.diverged)
    for x in ([0.05, 2.5, 0.01], [0.05, np.nan, 0.01], [0.05, np.inf, 0.0]):
        m = metrics.scenario_metrics(_rollout(x), GOAL, crit)
        assert bool(m.diverged) and not bool(m.success)
    nan_u = _rollout([0.0, 0.0, 0.0], u=[[0.0, 0.0], [np.nan, 0.0]])
    assert bool(metrics.scenario_metrics(nan_u, GOAL, crit).diverged)


def test_scenario_metrics_vmaps_like_a_loop():
    xs = jnp.array([[0.5, 0.1, 0.0], [0.2, 0.04, 0.0], [0.0, 3.0, 0.0]])
    crit = Criteria(tolerance=0.05, settle_time=DT, bound=2.0, u_max=(1.0, 1.0))
    batched = jax.vmap(lambda x: metrics.scenario_metrics(_rollout(x), GOAL, crit))(xs)
    for i, x in enumerate(xs):
        one = metrics.scenario_metrics(_rollout(x), GOAL, crit)
        for a, b in zip(batched, one):
            np.testing.assert_array_equal(a[i], b)
    np.testing.assert_array_equal(batched.success, [False, True, False])


def _tracking_run(**options):
    from diffwmr import book

    setup = book.example("3.9")
    return setup, dict(dt=setup.dt, steps=300, **{**setup.options, **options})


@pytest.mark.parametrize("checkpoint_every", [None, 70])
def test_running_totals_equal_the_metrics_of_the_stored_rollout(checkpoint_every):
    import diffwmr as dw

    setup, options = _tracking_run(checkpoint_every=checkpoint_every)
    u_max = (0.3, 0.5)  # the book's commands exceed these: the violation is not zero
    q0 = jnp.asarray(setup.q0) + jnp.array([0.2, -0.1, 0.4])
    args = (setup.model, setup.controller, setup.gains, q0)
    r = dw.simulate(*args, setup.reference, **options)
    s = dw.simulate(*args, setup.reference, accumulate=metrics.Running(u_max), **options)
    tot, ref = s.value, setup.reference
    e = metrics.errors(r, ref)
    dt = setup.dt
    expected = {
        "ise_position": metrics.ise(r, ref),
        "ise_heading": jnp.sum(e.heading**2) * dt,
        "itae_position": metrics.itae(r, ref),
        "itae_heading": jnp.sum(r.t * jnp.abs(e.heading)) * dt,
        "final_position": metrics.final_pose_error(r, ref)[0],
        "final_heading": metrics.final_pose_error(r, ref)[1],
        "max_error": metrics.max_error(r, ref),
        "effort": jnp.sum(r.u**2, axis=0) * dt,
        "smoothness": jnp.sum(jnp.diff(r.u, axis=0) ** 2, axis=0) / dt,
        "violation": metrics.violation(r, u_max),
    }
    assert float(tot.violation) > 0
    for name, value in expected.items():
        np.testing.assert_allclose(getattr(tot, name), value, rtol=1e-12, atol=1e-15, err_msg=name)
    np.testing.assert_allclose(metrics.smoothness(r), jnp.sum(tot.smoothness), rtol=1e-12)
    np.testing.assert_allclose(metrics.effort(r), jnp.sum(tot.effort), rtol=1e-12)
    # the same law, compiled as another loop: equal to rounding (FMA contraction may differ)
    np.testing.assert_allclose(s.q, r.q[-1], rtol=1e-13, atol=1e-14)
    assert bool(tot.finite)


def test_running_totals_flag_a_non_finite_run_and_batch_like_a_loop():
    import diffwmr as dw

    setup, options = _tracking_run()
    q0 = jnp.asarray(setup.q0)
    q0 = jnp.stack([q0, q0 + 0.1, jnp.array([jnp.nan, 0.0, 0.0])])
    # under jit the NaN start is not refused up front: it stands for a run that blew up
    run = jax.jit(
        lambda q: dw.simulate(
            setup.model,
            setup.controller,
            setup.gains,
            q,
            setup.reference,
            accumulate=metrics.Running(),
            **options,
        )
    )
    batched = run(q0)
    np.testing.assert_array_equal(batched.value.finite, [True, True, False])
    assert np.isnan(batched.value.max_error[2])
    for i in range(2):
        one = run(q0[i])
        for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(one)):
            np.testing.assert_allclose(a[i], b, rtol=1e-13)


def test_running_accumulates_only_the_fields_asked_for():
    import diffwmr as dw

    setup, options = _tracking_run()
    run = lambda acc: (
        dw.simulate(
            setup.model,
            setup.controller,
            setup.gains,
            setup.q0,
            setup.reference,
            accumulate=acc,
            **options,
        ).value
    )
    everything, some = run(metrics.Running()), run(metrics.Running(fields=("ise_position",)))
    assert everything.violation is None  # no u_max, no violation
    np.testing.assert_allclose(some.ise_position, everything.ise_position, rtol=1e-13)
    assert all(getattr(some, f) is None for f in metrics.Totals._fields if f != "ise_position")
    with pytest.raises(ValueError, match="fields must be among"):
        run(metrics.Running(fields=("ise",)))
    with pytest.raises(ValueError, match="needs u_max"):
        run(metrics.Running(fields=("violation",)))


@pytest.mark.parametrize(
    "criteria",
    [
        Criteria(),
        Criteria(tolerance=0.02, settle_time=3.3, heading_tolerance=0.05, u_max=(0.5, 2.0)),
        Criteria(tolerance=1e-4, settle_time=0.0, bound=0.01, u_max=(0.3, float("inf"))),
    ],
)
def test_running_metrics_equal_the_metrics_of_the_stored_rollout(criteria):
    import diffwmr as dw

    setup, options = _tracking_run()
    q0 = jnp.asarray(setup.q0) + jnp.array([[0.0, 0.0, 0.0], [0.3, -0.2, 1.0], [-0.4, 0.3, -2.5]])
    args = (setup.model, setup.controller, setup.gains, q0, setup.reference)
    stored = jax.vmap(
        lambda r: metrics.scenario_metrics(r, setup.reference, criteria),
        in_axes=(dw.Rollout(None, 0, 0),),
    )(dw.simulate(*args, **options))
    running = dw.simulate(*args, accumulate=metrics.RunningMetrics(criteria), **options).value
    for name, a, b in zip(metrics.ScenarioMetrics._fields, running, stored):
        np.testing.assert_allclose(a, b, rtol=1e-12, err_msg=name)
    # the set-ups exercise both outcomes of success, settling and saturation
    if criteria.u_max is not None:
        assert np.any(stored.saturation_time > 0)
    if criteria.bound == 0.01:  # the first start goes 0.017 m beyond its own 0.1 m
        assert np.any(stored.diverged) and not np.all(stored.diverged)


def test_accumulated_cost_gradient_matches_finite_differences_with_checkpoints(fd):
    import diffwmr as dw

    setup, options = _tracking_run(checkpoint_every=70)
    q0 = jnp.asarray(setup.q0) + jnp.array([0.2, -0.1, 0.4])
    acc = metrics.Running(fields=("ise_position", "smoothness"))

    def cost(gains):
        s = dw.simulate(setup.model, setup.controller, gains, q0, setup.reference,
                        accumulate=acc, **options)  # fmt: skip
        return s.value.ise_position + 1e-3 * jnp.sum(s.value.smoothness)

    gains = jax.tree_util.tree_map(jnp.asarray, setup.gains)
    grads = jax.jit(jax.grad(cost))(gains)
    expected = fd(cost, gains)
    for g, e in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_allclose(g, e, rtol=1e-5)
        assert abs(float(e)) > 1e-8
