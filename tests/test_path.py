"""Following line segments (book 3.2.3, Example 3.6)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book
from diffwmr.controllers import make
from diffwmr.references import Waypoints

TS = 0.03
POINTS = np.array([(3.0, 0.0), (6.0, 4.0), (3.0, 4.0), (3.0, 1.0), (0.0, 3.0)])


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def numpy_example_3_6(points=POINTS, q0=(5.0, 1.0, 0.6 * np.pi), K1=5.0, K2=3.0, V0=0.4):
    """The book's segment-following loop, step by step; also returns the segment per step."""
    q, i = np.array(q0, float), 0
    qs, us, segments = [q.copy()], [], []
    for _ in range(book.book_steps(30.0, TS)):
        v = points[i + 1] - points[i]
        r = q[:2] - points[i]
        if v @ r / (v @ v) > 1 and i < len(points) - 2:
            i += 1
            v = points[i + 1] - points[i]
            r = q[:2] - points[i]
        vn = np.array([v[1], -v[0]])
        dn = vn @ r / (vn @ vn)
        phi_ref = wrap(math.atan2(v[1], v[0]) + math.atan(K1 * dn))
        e = wrap(phi_ref - q[2])
        u = (V0 * math.cos(e), K2 * e)
        q = q + TS * np.array([u[0] * math.cos(q[2]), u[0] * math.sin(q[2]), u[1]])
        q[2] = wrap(q[2])
        qs.append(q.copy())
        us.append(u)
        segments.append(i)
    return np.array(qs), np.array(us), np.array(segments)


def controller_states(ctrl, gains, rollout, reference):
    """Replay the controller over the rollout's poses: the state after each step."""

    def body(state, qt):
        u, state = ctrl.step(gains, state, qt[:3], reference, qt[3])
        return state, (u, state)

    qt = jnp.concatenate([rollout.q[:-1], rollout.t[:-1, None]], axis=1)
    _, (u, states) = jax.lax.scan(body, ctrl.init(gains, rollout.q[0], reference), qt)
    return u, states


def test_example_3_6_matches_independent_numpy_implementation():
    setup = book.example("3.6")
    assert setup.steps == 1001 and setup.q0 == (5.0, 1.0, 0.6 * math.pi)
    r = setup.run()
    q_ref, u_ref, segments_ref = numpy_example_3_6()
    assert np.max(np.abs(np.asarray(r.q) - q_ref)) < 1e-9
    assert np.max(np.abs(np.asarray(r.u) - u_ref)) < 1e-9
    u, states = controller_states(setup.controller, setup.gains, r, setup.reference)
    assert np.allclose(u, r.u, atol=1e-12)  # the jitted replay is the rollout
    assert np.array_equal(np.asarray(states.segment), segments_ref)


def test_switches_in_order_exactly_when_u_exceeds_one_and_converges_to_each_segment():
    setup = book.example("3.6")
    r = setup.run()
    _, states = controller_states(setup.controller, setup.gains, r, setup.reference)
    seg = np.asarray(states.segment)
    previous = np.concatenate([[0], seg[:-1]])
    assert set(np.unique(seg)) == {0, 1, 2, 3} and np.all(np.diff(seg) >= 0)
    q = np.asarray(r.q[:-1])
    for k in range(len(seg)):
        i = previous[k]
        v, rel = POINTS[i + 1] - POINTS[i], q[k, :2] - POINTS[i]
        u = v @ rel / (v @ v)
        assert seg[k] == (i + 1 if u > 1 and i < len(POINTS) - 2 else i)
    for i in range(3):  # on segment i just before the switch to i + 1
        k = np.argmax(seg > i) - 1
        v, rel = POINTS[i + 1] - POINTS[i], q[k, :2] - POINTS[i]
        distance = abs(v[1] * rel[0] - v[0] * rel[1]) / np.hypot(*v)
        assert distance < 0.05, (i, distance)


def test_no_switch_exactly_at_a_segment_end_and_finite_gradients_there():
    ctrl = make("line_segments")
    ref = Waypoints(jnp.asarray(POINTS))
    gains = ctrl.default_gains

    for q in (jnp.array([6.0, 4.0, 0.3]), jnp.array([3.0, 0.0, -1.0])):  # T_2 (u = 1), T_1
        state = ctrl.init(gains, q, ref)
        u, new = ctrl.step(gains, state, q, ref, 0.0)
        assert int(new.segment) == 0

        def f(q, gains):
            return jnp.sum(ctrl.step(gains, state, q, ref, 0.0)[0])

        g_q, g_gains = jax.grad(f, argnums=(0, 1))(q, gains)
        assert np.all(np.isfinite(u)) and np.all(np.isfinite(g_q))
        assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g_gains))
    # the end of the last segment: u > 1 there never switches past it
    q = jnp.array([-3.0, 5.0, 0.0])
    state = ctrl.init(gains, q, ref)._replace(segment=jnp.int32(3))
    assert int(ctrl.step(gains, state, q, ref, 0.0)[1].segment) == 3


def transform(q, theta, b):
    c, s = jnp.cos(theta), jnp.sin(theta)
    x, y = c * q[..., 0] - s * q[..., 1] + b[0], s * q[..., 0] + c * q[..., 1] + b[1]
    return jnp.stack([x, y] + ([q[..., 2] + theta] if q.shape[-1] == 3 else []), -1)


def test_rotating_and_translating_the_scene_moves_the_trajectory_alike():
    setup = book.example("3.6")
    theta, b = -2.4, jnp.array([1.0, -7.0])
    r = setup.run()
    moved = setup.run(
        q0=transform(jnp.asarray(setup.q0), theta, b),
        reference=Waypoints(transform(jnp.asarray(POINTS), theta, b)),
    )
    expected = transform(r.q, theta, b)
    assert np.max(np.abs(moved.q[:, :2] - expected[:, :2])) < 1e-9
    assert np.max(np.abs(wrap(np.asarray(moved.q[:, 2] - expected[:, 2])))) < 1e-9


@pytest.mark.parametrize("drive", ["diff", "ackermann"])
def test_converges_to_the_path_from_1000_starts(drive):
    """From starts around the first segment, the robot ends on the last segment, past its end.

    The differential drive takes a right-angle corner; a car a gentle one, starting within
    ±45° of the path and 0.5 m of it: ``v = V0 cos e_φ`` vanishes at ``e_φ = ±90°``, where a
    car cannot turn.
    """
    ctrl = make("line_segments")
    if drive == "diff":
        model, points, offset, heading = dw.DiffDrive(), [(0, 0), (4, 0), (4, 4)], 1.0, np.pi
    else:
        model, points, offset, heading = dw.Ackermann(d=0.1), [(0, 0), (4, 0), (8, 2)], 0.5, 0.8
    points = np.array(points, float)
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    n = 1000
    q0 = jnp.stack(
        [
            jax.random.uniform(k1, (n,), minval=-1.0, maxval=2.0),
            jax.random.uniform(k2, (n,), minval=-offset, maxval=offset),
            jax.random.uniform(k3, (n,), minval=-heading, maxval=heading),
        ],
        -1,
    )
    r = dw.simulate(model, ctrl, ctrl.default_gains, q0, Waypoints(points), dt=TS, steps=1001)
    q = np.asarray(r.q[:, -1])
    v, rel = points[2] - points[1], q[:, :2] - points[1]
    assert np.max(np.abs(v[1] * rel[:, 0] - v[0] * rel[:, 1]) / np.hypot(*v)) < 0.01
    assert np.max(np.abs(wrap(q[:, 2] - math.atan2(v[1], v[0])))) < 0.01
    assert np.all(rel @ v / (v @ v) > 1)  # the last segment is followed past its end


def test_pid_option_adds_integral_and_derivative_terms():
    ctrl = make("line_segments", pid=True, dt=TS)
    gains = ctrl.default_gains._replace(Ki=0.5, Kd=0.1)
    ref = Waypoints(jnp.asarray(POINTS))
    r = dw.simulate(dw.DiffDrive(), ctrl, gains, (5.0, 1.0, 0.6 * np.pi), ref, dt=TS, steps=200)
    _, states = controller_states(ctrl, gains, r, ref)
    e = np.asarray(states.error)
    integral = np.concatenate([[0.0], np.cumsum(TS * e)[:-1]])
    e_prev = np.concatenate([[e[0]], e[:-1]])
    omega = 3.0 * e + 0.5 * integral + 0.1 * wrap(e - e_prev) / TS
    # e[0] equals the error at q0 stored by init, so the first derivative term is zero
    assert np.allclose(r.u[:, 1], omega, atol=1e-12)
    with pytest.raises(ValueError, match="pid=True needs the sampling time dt"):
        make("line_segments", pid=True)


def test_smooth_switch_tends_to_the_hard_law_and_gives_k1_gradients(fd):
    setup = book.example("3.6")
    hard = np.asarray(setup.run().q)
    errors = []
    for temperature in (1e-2, 1e-7):
        smooth = setup._replace(controller=make("line_segments", temperature=temperature))
        errors.append(np.max(np.abs(np.asarray(smooth.run().q) - hard)))
    assert errors[1] < 1e-6 < errors[0]

    smooth = make("line_segments", temperature=0.05)

    def cost(p):
        gains = smooth.default_gains._replace(K1=p[0], K2=p[1])
        r = dw.simulate(dw.DiffDrive(), smooth, gains, setup.q0, setup.reference, dt=TS, steps=300)
        return jnp.sum((r.q[-1, :2] - jnp.array([3.0, 4.0])) ** 2)

    p = jnp.array([5.0, 3.0])
    assert np.allclose(jax.grad(cost)(p), fd(cost, p), rtol=1e-4, atol=1e-8)


def test_check_names_the_bad_gain():
    ctrl = make("line_segments")
    for field in ("K1", "K2", "V0"):
        with pytest.raises(ValueError, match=f"gain {field} must be > 0"):
            ctrl.check(ctrl.default_gains._replace(**{field: -1.0}))
    with pytest.raises(ValueError, match="gain Ki must be >= 0"):
        ctrl.check(ctrl.default_gains._replace(Ki=-1.0))


def test_soft_switch_circular_mean_is_finite_where_the_weighted_vectors_cancel():
    """The weighted mean heading error is atan2(Σ w sin e, Σ w cos e); where the weighted unit
    vectors cancel (here: weights all 0) it is atan2(0, 0) = 0, finite in value and gradient."""
    ctrl = make("line_segments", temperature=0.05)
    ref = Waypoints(jnp.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]))
    state = ctrl.init(ctrl.default_gains, jnp.array([1.0, 0.5, 0.3]), ref)
    state = state._replace(segment=jnp.zeros_like(state.segment))

    def omega(q, gains):
        return ctrl.step(gains, state, q, ref, 0.0)[0][1]

    with jax.debug_nans(True):
        value = omega(jnp.array([1.0, 0.5, 0.3]), ctrl.default_gains)
        grads = jax.grad(omega, argnums=(0, 1))(jnp.array([1.0, 0.5, 0.3]), ctrl.default_gains)
    assert float(value) == 0.0
    assert all(np.all(np.asarray(g) == 0.0) for g in jax.tree_util.tree_leaves(grads))
