import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.references import FigureEight, Pose
from tests.test_references import figure_eight_closed_form

TS, STEPS = 0.033, 910
sim_module = importlib.import_module("diffwmr.simulate")


def numpy_feedforward_euler(steps, dt, d=None):
    """Book 3.22–3.23 step by step in NumPy, independent of diffwmr."""
    t = np.arange(steps) * dt
    v, phi0, omega = figure_eight_closed_form(np.concatenate([[0.0], t]))
    v, omega = v[1:], omega[1:]
    q = np.array([1.1, 0.9, phi0[0]])
    out = [q.copy()]
    for k in range(steps):
        turn = omega[k] if d is None else v[k] / d * np.tan(np.arctan(d * omega[k] / v[k]))
        q = q + dt * np.array([v[k] * np.cos(q[2]), v[k] * np.sin(q[2]), turn])
        q[2] = (q[2] + np.pi) % (2 * np.pi) - np.pi
        out.append(q.copy())
    return np.array(out)


def q0_on_reference():
    return FigureEight().sample(0.0).pose


@pytest.mark.parametrize("model", [dw.DiffDrive(), dw.Ackermann(d=0.1, alpha_max=1.5)])
def test_open_loop_feedforward_matches_numpy_book_euler(model):
    ff = make("feedforward")
    r = dw.simulate(
        model, ff, ff.default_gains, q0_on_reference(), FigureEight(), dt=TS, steps=STEPS
    )
    expected = numpy_feedforward_euler(STEPS, TS, d=getattr(model, "d", None))
    assert r.t.shape == (STEPS + 1,) and r.q.shape == (STEPS + 1, 3) and r.u.shape == (STEPS, 2)
    assert np.abs(r.q - expected).max() < 1e-9


def test_open_loop_feedforward_with_rk4_and_small_dt_stays_on_reference():
    ff = make("feedforward")
    r = dw.simulate(
        dw.DiffDrive(),
        ff,
        (),
        q0_on_reference(),
        FigureEight(),
        dt=1e-3,
        steps=30000,
        integrator="rk4",
    )
    ref = jax.vmap(FigureEight().sample)(r.t)
    assert np.max(np.hypot(r.q[:, 0] - ref.x, r.q[:, 1] - ref.y)) < 5e-4


def closed_loop_cost(gains, model, q0):
    ctrl = make("orientation", drive="ackermann")
    r = dw.simulate(model, ctrl, gains, q0, FigureEight(), dt=0.03, steps=200)
    return jnp.sum((r.q[:, 2] - 0.3) ** 2) + jnp.sum(r.q[:, :2] ** 2)


GAINS = make("orientation", drive="ackermann").default_gains._replace(
    K=jnp.asarray(1.5), V=jnp.asarray(0.4)
)
MODEL = dw.Ackermann(d=jnp.asarray(0.12), alpha_max=jnp.asarray(0.7))
Q0 = jnp.array([1.0, 0.5, 0.2])


def test_jit_equals_eager_and_vmap_equals_loop():
    ctrl = make("orientation", drive="ackermann")
    eager = dw.simulate(MODEL, ctrl, GAINS, Q0, FigureEight(), dt=0.03, steps=100)
    jitted = jax.jit(lambda g: dw.simulate(MODEL, ctrl, g, Q0, FigureEight(), dt=0.03, steps=100))
    assert np.allclose(eager.q, jitted(GAINS).q, atol=1e-13)
    q0s = Q0 + jnp.linspace(-0.5, 0.5, 6)[:, None]
    batched = dw.simulate(MODEL, ctrl, GAINS, q0s, FigureEight(), dt=0.03, steps=100)
    looped = np.stack(
        [dw.simulate(MODEL, ctrl, GAINS, q, FigureEight(), dt=0.03, steps=100).q for q in q0s]
    )
    assert batched.q.shape == (6, 101, 3)
    assert np.allclose(batched.q, looped, atol=1e-13)
    ks = jnp.array([0.5, 1.0, 2.0])
    by_vmap = jax.vmap(
        lambda k: (
            dw.simulate(MODEL, ctrl, GAINS._replace(K=k), Q0, FigureEight(), dt=0.03, steps=100).q
        )
    )(ks)
    for k, q in zip(ks, by_vmap):
        assert np.allclose(
            q,
            dw.simulate(MODEL, ctrl, GAINS._replace(K=k), Q0, FigureEight(), dt=0.03, steps=100).q,
            atol=1e-13,
        )


def test_new_gains_starts_and_batches_do_not_recompile():
    ctrl = make("orientation", drive="ackermann")
    run = lambda g, q0: dw.simulate(MODEL, ctrl, g, q0, FigureEight(), dt=0.03, steps=77)
    run(GAINS, Q0)
    size = sim_module._rollout._cache_size()
    run(GAINS._replace(K=jnp.asarray(2.5)), Q0 + 0.1)
    run(GAINS._replace(V=jnp.asarray(0.1)), Q0 - 0.3)
    assert sim_module._rollout._cache_size() == size
    assert make("orientation", drive="ackermann") is ctrl


def test_gradients_match_central_finite_differences(fd):
    for argnum, x in ((0, GAINS), (1, MODEL), (2, Q0)):

        def f(x, argnum=argnum):
            args = [GAINS, MODEL, Q0]
            args[argnum] = x
            return closed_loop_cost(*args)

        auto = jax.grad(f)(x)
        numeric = fd(f, x)
        for a, n in zip(jax.tree_util.tree_leaves(auto), jax.tree_util.tree_leaves(numeric)):
            assert np.allclose(a, n, rtol=1e-5, atol=1e-7), (argnum, a, n)


def test_no_nan_standing_on_the_goal_or_at_zero_speed():
    fm = make("forward_motion", v_max=0.5)
    goal = Pose(1.0, 2.0, 0.0)

    def cost_at_goal(K, q0):
        r = dw.simulate(
            dw.DiffDrive(), fm, fm.default_gains._replace(K=K), q0, goal, dt=0.03, steps=20
        )
        return jnp.sum(r.q**2) + jnp.sum(r.u**2)

    q0 = jnp.array([1.0, 2.0, 0.3])
    vals = [cost_at_goal(1.0, q0), *jax.grad(cost_at_goal, argnums=(0, 1))(1.0, q0)]
    assert all(np.all(np.isfinite(v)) for v in vals)

    turn = make("orientation")  # V = 0: a unicycle command (0, ω) given to a car

    def cost_still(K):
        r = dw.simulate(
            dw.Ackermann(), turn, turn.default_gains._replace(K=K), q0, goal, dt=0.03, steps=20
        )
        return jnp.sum(r.u**2) + jnp.sum(r.q**2)

    assert np.isfinite(cost_still(1.0)) and np.isfinite(jax.grad(cost_still)(1.0))


def test_measurement_noise_is_reproducible_and_keyed():
    ctrl = make("orientation", drive="ackermann")
    noise = dw.Noise(measurement=jnp.array([0.0, 0.0, 0.05]), slip=jnp.array([0.1, 0.0]))
    run = lambda key: (
        dw.simulate(
            MODEL, ctrl, GAINS, Q0, FigureEight(), dt=0.03, steps=50, noise=noise, key=key
        ).q
    )
    a, b, c = run(jax.random.key(1)), run(jax.random.key(1)), run(jax.random.key(2))
    assert np.array_equal(a, b) and not np.allclose(a, c)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dt=0.0), "dt must be a positive"),
        (dict(dt=-0.1), "dt must be a positive"),
        (dict(dt=float("nan")), "dt must be a positive"),
        (dict(dt=float("inf")), "dt must be a positive"),
        (dict(steps=0), "steps must be a positive integer"),
        (dict(steps=2.5), "steps must be a positive integer"),
        (dict(steps=True), "steps must be a positive integer"),
        (dict(q0=jnp.zeros(2)), r"q0 must have shape \(3,\)"),
        (dict(q0=jnp.array([0.0, np.nan, 0.0])), "q0 must be finite"),
        (dict(gains=GAINS._replace(K=jnp.nan)), r"gains.*K.* must be finite"),
        (dict(gains=GAINS._replace(K=-1.0)), "gain K must be > 0"),
        (dict(integrator="rk5"), r"integrator must be one of \['euler', 'exact', 'rk4'\]"),
        (dict(noise=dw.Noise(measurement=jnp.ones(3))), "noise needs a PRNG key"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(kwargs, match):
    args = dict(
        model=MODEL,
        controller=make("orientation", drive="ackermann"),
        gains=GAINS,
        q0=Q0,
        reference=FigureEight(),
        dt=0.03,
        steps=10,
    )
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        dw.simulate(
            args.pop("model"),
            args.pop("controller"),
            args.pop("gains"),
            args.pop("q0"),
            args.pop("reference"),
            **args,
        )


def test_sampled_controller_refuses_another_dt():
    pi = make("orientation_pi", dt=0.03)
    with pytest.raises(ValueError, match="differs from the sampling time"):
        dw.simulate(dw.DiffDrive(), pi, pi.default_gains, Q0, Pose(), dt=0.01, steps=10)


def test_checkpointed_rollout_equals_plain_in_value_and_gradient():
    ctrl = make("orientation", drive="ackermann")

    def cost(gains, block):
        r = dw.simulate(
            MODEL, ctrl, gains, Q0, FigureEight(), dt=0.03, steps=103, checkpoint_every=block
        )
        return jnp.sum(r.q**2) + jnp.sum(r.u**2), r

    (plain, r_plain), g_plain = jax.value_and_grad(cost, has_aux=True)(GAINS, None)
    (blocked, r_blocked), g_blocked = jax.value_and_grad(cost, has_aux=True)(GAINS, 10)
    assert r_blocked.q.shape == r_plain.q.shape and r_blocked.u.shape == r_plain.u.shape
    assert np.allclose(r_plain.q, r_blocked.q, atol=1e-13) and np.isclose(plain, blocked)
    for a, b in zip(jax.tree_util.tree_leaves(g_plain), jax.tree_util.tree_leaves(g_blocked)):
        assert np.allclose(a, b, rtol=1e-10)
    with pytest.raises(ValueError, match="checkpoint_every must be None or a positive integer"):
        cost(GAINS, 0)


def test_accumulate_refuses_what_is_not_a_hashable_accumulator():
    from diffwmr import book

    setup = book.example("3.9")
    with pytest.raises(TypeError, match="init, update and result"):
        setup.run(accumulate=object())
    with pytest.raises(TypeError, match="hashable"):
        setup.run(accumulate=metrics.Running(fields=["ise_position"]))


def test_a_delay_queue_costs_vmap_and_jvp_one_trace_of_the_step():
    # vmap's and jvp's rules for lax.scan trace the step again for every carry that starts
    # unbatched (or without a tangent) and becomes so inside the loop: a 6-slot delay queue
    # cost 8 traces per rollout. The initial carry is tied to the inputs, so it costs one.
    from jax.custom_batching import custom_vmap

    from diffwmr.actuators import Actuator, Delay

    counts = {"jvp": 0, "vmap": 0}

    @jax.custom_jvp
    def seen_by_jvp(u):
        return u

    @seen_by_jvp.defjvp
    def _(primals, tangents):
        counts["jvp"] += 1
        return primals[0], tangents[0]

    @custom_vmap
    def seen_by_vmap(u):
        return u

    @seen_by_vmap.def_vmap
    def _(axis_size, in_batched, u):
        counts["vmap"] += 1
        return u, in_batched[0]

    setup = dw.book.example("3.9")
    law = setup.controller

    def step(gains, state, q, reference, t):
        u, state = law.step(gains, state, q, reference, t)
        return seen_by_vmap(seen_by_jvp(jnp.asarray(u))), state

    counting = law._replace(step=step)
    actuator = Actuator(delay=Delay(jnp.asarray(6), 6))

    def final_x(zeta, q0):
        gains = setup.gains._replace(zeta=zeta)
        r = dw.simulate(setup.model, counting, gains, q0, setup.reference, dt=setup.dt,
                        steps=50, actuator=actuator)
        return r.q[-1, 0]

    starts = jnp.asarray(setup.q0) + jnp.linspace(0, 0.1, 3)[:, None]
    jax.make_jaxpr(jax.vmap(jax.jacfwd(final_x), in_axes=(None, 0)))(0.9, starts)
    assert counts == {"jvp": 1, "vmap": 1}
