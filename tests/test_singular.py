"""Singular points stay finite in value AND gradient (issue 9), under ``jax.debug_nans``,
with both reverse-mode adjoints of ``simulate`` (issue 14: the plain scan's and the
recomputing custom one, which must agree). Each law's scene runs one adjoint in the default
suite, the two taking turns over the laws (each one's gradient program compiles in ≈ 1 s),
and both, compared, under ``-m slow``; that the adjoints agree on every law is also checked
away from singular points (``tests/test_adjoint.py``).

The robot exactly on its goal (``D = 0``), at standstill (``v = 0``: feedback linearisation,
the Ackermann conversion), zero heading error (``sin e/e``), the error exactly abeam
(``e = ±π/2`` in ``arctan(tan e)``), headings across ``±π``, and a reference that stops
(``v_ref = 0``) — for every registered law concerned (scenes from ``tests/laws.py``).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr._math import fold_half, sinc
from diffwmr.controllers import make
from diffwmr.models import Ackermann, DiffDrive
from diffwmr.references import Pose, Trajectory, Waypoints
from tests.laws import FIRST, NOT_DIFFERENTIABLE, POINTS, TS

STEPS = 25
ADJOINTS = ("autodiff", "recompute")


def by_turns(scenes):
    """``(scene, adjoints)`` cases: each scene with one adjoint, alternating, and (marked slow)
    with both."""
    cases = []
    for i, scene in enumerate(scenes):
        one = ADJOINTS[i % 2]
        cases.append(pytest.param(scene, (one,), id=f"{scene.label}-{one}"))
        cases.append(
            pytest.param(scene, ADJOINTS, id=f"{scene.label}-both", marks=pytest.mark.slow)
        )
    return cases


def _assert_same(grads, name):
    """The adjoints' gradients agree (to rounding)."""
    first, *others = [jax.tree_util.tree_leaves(g) for g in grads]
    for other in others:
        for a, b in zip(first, other):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=name)


def _float_leaves(gains):
    return [
        x
        for x in jax.tree_util.tree_leaves(gains)
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
    ]


def assert_finite(
    name, model, ctrl, gains, q0, reference, steps=STEPS, grad=True, adjoints=ADJOINTS
):
    """The rollout and the gradient of a cost in the gains and the start are finite, and the
    same by each of ``adjoints``."""
    q0 = jnp.asarray(q0, float)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, float), gains)

    def cost(gains, q0, adjoint="autodiff"):
        r = dw.simulate(model, ctrl, gains, q0, reference, dt=TS, steps=steps, adjoint=adjoint)
        return jnp.sum(r.q[:, :2] ** 2) + jnp.sum(jnp.cos(r.q[:, 2])) + jnp.sum(r.u**2), r

    def gradients(gains, q0):
        return [
            jax.value_and_grad(cost, (0, 1), has_aux=True)(gains, q0, adjoint)
            for adjoint in adjoints
        ]

    with jax.debug_nans(True):
        if grad and name not in NOT_DIFFERENTIABLE:
            results = jax.jit(gradients)(gains, q0)
            for _, (g_gains, g_q0) in results:
                assert all(np.all(np.isfinite(g)) for g in _float_leaves(g_gains)), name
                assert np.all(np.isfinite(g_q0)), name
            _assert_same([g for _, g in results], name)
            r = results[0][0][1]
        else:
            r = jax.jit(cost)(gains, q0)[1]
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.u)), name
    return r


# --- D = 0: the robot exactly on its goal -------------------------------------------------------

POSE_LAWS = [
    s
    for s in FIRST.values()
    if isinstance(s.reference, (Pose, Waypoints))
    and s.name not in ("constant", "orientation", "orientation_pi")
]


def _own_singular_point(name, goal, gains):
    """The intermediate point (``d_t = 0``) and the circle centre (the tangent degenerates)."""
    if name == "intermediate_point":
        return (goal.x - gains.r * math.cos(goal.phi), goal.y - gains.r * math.sin(goal.phi), 0.0)
    if name == "line_circle":
        return (goal.x - gains.R * math.sin(goal.phi), goal.y + gains.R * math.cos(goal.phi), 1.0)
    return None


@pytest.mark.parametrize("scene, adjoints", by_turns(POSE_LAWS))
def test_pose_law_started_exactly_on_its_goal_is_finite(scene, adjoints):
    """On the goal with its heading, and on the goal point with a heading the law would not
    choose (``atan2(0, 0)``); line segments on the last and on an inner waypoint; the
    intermediate point and the line + circle centre at their own singular points."""
    ctrl = scene.controller()
    ref = scene.reference
    if isinstance(ref, Waypoints):
        starts = [(*POINTS[-1], 0.3), (*POINTS[1], -2.0)]
    else:
        starts = [(ref.x, ref.y, ref.phi), (ref.x, ref.y, ref.phi + 2.5)]
        own = _own_singular_point(scene.name, ref, ctrl.default_gains)
        starts += [] if own is None else [own]
    r = assert_finite(
        scene.name, scene.model, ctrl, ctrl.default_gains, starts, ref, adjoints=adjoints
    )
    if scene.name not in ("line_segments", "visual_servoing"):
        assert np.allclose(r.q[0, :, :2], np.asarray(starts[0])[:2], atol=1e-2), scene.label


def test_a_repeated_waypoint_has_finite_gradients():
    points = jnp.asarray(((0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 1.0)))
    ctrl = make("line_segments")

    def cost(points, adjoint):
        r = dw.simulate(
            DiffDrive(),
            ctrl,
            ctrl.default_gains,
            (0.5, 0.2, 0.0),
            Waypoints(points),
            dt=TS,
            steps=80,
            adjoint=adjoint,
        )
        return jnp.sum(r.q[:, :2] ** 2)

    with jax.debug_nans(True):
        grads = jax.jit(lambda p: [jax.grad(cost)(p, a) for a in ADJOINTS])(points)
    assert all(np.all(np.isfinite(g)) for g in grads)
    _assert_same(grads, "repeated waypoint")
    # The zero-length segment is passed at once: the robot goes on up the last segment.
    r = dw.simulate(
        DiffDrive(), ctrl, ctrl.default_gains, (0.5, 0.2, 0.0), Waypoints(points), dt=TS, steps=300
    )
    assert r.q[-1, 1] > 0.6 and abs(r.q[-1, 0] - 1.0) < 0.1


# --- v = 0: standstill ------------------------------------------------------------------------


def test_feedback_linearization_at_standstill_is_finite_and_leaves_it():
    ctrl = make("feedback_linearization", dt=TS)
    # A goal pose: v_ref(0) = 0, so the integrator starts at v = 0 where F is singular.
    r = assert_finite(
        "feedback_linearization",
        DiffDrive(),
        ctrl,
        ctrl.default_gains,
        (0.0, 0.0, 0.0),
        Pose(1.0, 0.5, 0.0),
        steps=150,
    )
    assert abs(r.u[0, 0]) > 0  # v̇ is unaffected by the regularisation: the robot sets off
    assert np.hypot(*(r.q[-1, :2] - np.array([1.0, 0.5]))) < 0.5


def test_ackermann_conversion_at_standstill():
    """``α = arctan(d ω / v)`` at ``v = 0``; in rollouts: linear tracking on a car below."""
    car = Ackermann(d=0.1, alpha_max=math.pi / 4)
    with jax.debug_nans(True):
        for v, omega in ((0.0, 1.0), (0.0, 0.0), (1e-9, -2.0)):
            g = jax.grad(lambda a: car.steering(a[0], a[1]))(jnp.array([v, omega]))
            assert np.all(np.isfinite(g)) and float(car.steering(v, omega)) == 0.0


# --- e_φ = 0 and e_φ = ±π/2 -------------------------------------------------------------------


def test_sinc_and_fold_half_at_their_singular_points():
    with jax.debug_nans(True):
        assert float(jax.grad(sinc)(0.0)) == 0.0 and float(sinc(0.0)) == 1.0
        for e in (math.pi / 2, -math.pi / 2, jnp.nextafter(math.pi / 2, 0.0)):
            assert abs(float(fold_half(e))) <= math.pi / 2 + 1e-15
            assert float(jax.grad(fold_half)(e)) == 1.0


ABEAM = [
    ("reference_position", {"upgraded": True}),
    ("reference_position", {"upgraded": True, "drive": "ackermann"}),
    ("moving_point", {"drive": "diff"}),
    ("moving_point", {}),
]


@pytest.mark.parametrize("name, config", ABEAM, ids=[f"{n}{c}" for n, c in ABEAM])
def test_goal_exactly_abeam_arctan_tan_laws(name, config):
    """``e = ±π/2`` exactly: ``arctan(tan e)`` and ``sgn(cos e)`` at their singular point —
    the goal on the left (heading 0) and on the right (heading π)."""
    ctrl = make(name, **config)
    model = Ackermann() if ctrl.command == "ackermann" else DiffDrive()
    starts = [(0.0, 0.0, 0.0), (0.0, 0.0, math.pi)]
    r = assert_finite(name, model, ctrl, ctrl.default_gains, starts, Pose(0.0, 1.0, 0.0), 60)
    assert np.all(np.hypot(r.q[:, -1, 0], r.q[:, -1, 1] - 1.0) < 0.9)  # both make progress
    assert np.all(r.q[:, -1, 1] > 0)  # toward the goal's side


# --- headings across ±π -----------------------------------------------------------------------


def test_constant_turn_across_pi_is_continuous_and_matches_the_closed_form(fd):
    ctrl = make("constant")
    q0 = jnp.array([0.0, 0.0, math.pi - 0.2])

    def run(gains, adjoint="autodiff"):
        return dw.simulate(DiffDrive(), ctrl, gains, q0, Pose(), dt=TS, steps=40, adjoint=adjoint)

    gains = ctrl.default_gains._replace(v=jnp.asarray(0.3), omega=jnp.asarray(0.5))
    r = run(gains)
    assert np.any(r.q[:, 2] < 0) and np.all(np.abs(r.q[:, 2]) <= math.pi)  # it wrapped
    steps = np.diff(np.unwrap(np.asarray(r.q[:, 2])))
    np.testing.assert_allclose(steps, 0.5 * TS, atol=1e-12)
    np.testing.assert_allclose(np.hypot(*np.diff(r.q[:, :2], axis=0).T), 0.3 * TS, atol=1e-12)

    def cost(gains, adjoint="autodiff"):
        q = run(gains, adjoint).q
        return jnp.sum(q[:, 0] ** 2 + q[:, 1]) + jnp.sum(jnp.sin(q[:, 2]))

    g_fd = fd(cost, gains)
    for adjoint in ADJOINTS:
        with jax.debug_nans(True):
            g = jax.grad(cost)(gains, adjoint)
        np.testing.assert_allclose(np.array(g), np.array(g_fd), rtol=1e-6, atol=1e-8)


def test_pose_law_driving_across_pi_has_gradients_equal_to_finite_differences(fd):
    """The heading crosses ±π on the way to a goal behind: the wrap does not break d/dgains."""
    ctrl = make("reference_position")
    goal = Pose(-2.0, -0.5, 0.0)
    q0 = jnp.array([0.0, 0.0, math.pi - 0.3])

    def run(k, adjoint="autodiff"):
        gains = ctrl.default_gains._replace(K1=k[0], K2=k[1])
        return dw.simulate(DiffDrive(), ctrl, gains, q0, goal, dt=TS, steps=60, adjoint=adjoint).q

    def cost(k, adjoint="autodiff"):
        q = run(k, adjoint)
        return jnp.sum((q[:, 0] + 2.0) ** 2 + (q[:, 1] + 0.5) ** 2)

    k = jnp.array([2.0, 0.5])
    q = run(k)
    assert np.any(q[:, 2] < 0) and np.any(q[:, 2] > 2.5)  # it crossed ±π
    g_fd = fd(cost, k)
    for adjoint in ADJOINTS:
        with jax.debug_nans(True):
            g = jax.grad(cost)(k, adjoint)
        np.testing.assert_allclose(g, g_fd, rtol=1e-5)


# --- tracking: headings across ±π, zero error, a reference that stops or stands still ---------

T_STOP = 20 * TS  # the stopping reference stands still at the 21st sample


def _arc(t, p):
    """A point on the unit circle about ``(0.2, 0.1)`` at ``s = phase + rate t + c (t − t0)³``."""
    phase, rate, cubic, t0 = p
    s = phase + rate * t + cubic * (t - t0) ** 3
    return 0.2 + jnp.cos(s), 0.1 + jnp.sin(s)


# (phase, rate, cubic, t0): at phase π/2 the heading starts at π and crosses to −π at once;
# the cubic arc stops (ṡ = s̈ = 0) at T_STOP; with rate = cubic = 0 it stands still.
CROSSING, STOPS, STILL = (math.pi / 2, 0.5, 0.0, 0.0), (0.0, 0.0, 2.0, T_STOP), (1.0, 0, 0, 0)
CASES = {"crossing": CROSSING, "on the reference": CROSSING, "stops": STOPS, "still": STILL}


def _start(name, params):
    q = Trajectory(_arc, jnp.asarray(params)).sample(0.0).pose
    return q if name == "on the reference" else q + jnp.array([0.03, -0.04, 0.06])


def test_the_references_cross_pi_stop_and_stand_still():
    crossing, stops, still = (Trajectory(_arc, jnp.asarray(p)) for p in (CROSSING, STOPS, STILL))
    assert abs(float(crossing.sample(0.0).phi)) == pytest.approx(math.pi, abs=1e-12)
    assert -3.0 < float(crossing.sample(0.3).phi) < -2.5  # past the wrap
    ref = stops.sample(T_STOP)
    assert float(ref.v) == 0.0 and float(ref.omega) == 0.0
    assert float(stops.sample(T_STOP - 0.3).v) > 0.1
    assert float(still.sample(0.7).v) == 0.0


TRACKING = [s for s in FIRST.values() if s.tracking]
STEPS_TRACK = 45


@pytest.mark.parametrize("scene, adjoints", by_turns(TRACKING))
def test_tracking_law_across_pi_on_the_reference_and_when_the_reference_stops(scene, adjoints):
    """One batched rollout per law: heading across ``±π``, started exactly on the reference
    (``e = 0``: ``sin e_φ/e_φ``), a reference that stops (``v_ref = 0`` at ``T_STOP``) and one
    that stands still (``v_ref ≡ ω_ref ≡ 0``: the scheduled gains ``√(ω² + g v²)`` vanish)."""
    ctrl = scene.controller()
    params = jnp.asarray(list(CASES.values()), float)
    starts = jnp.stack([_start(name, p) for name, p in CASES.items()])
    # linear tracking drives a car: the Ackermann conversion where the reference stops
    model, gains = (
        Ackermann(d=0.1, alpha_max=math.pi / 4) if scene.name == "linear_tracking" else scene.model,
        jax.tree_util.tree_map(lambda x: jnp.asarray(x, float), ctrl.default_gains),
    )

    def rollouts(gains, starts, adjoint):
        one = lambda p, q0: dw.simulate(
            model, ctrl, gains, q0, Trajectory(_arc, p), dt=TS, steps=STEPS_TRACK, adjoint=adjoint
        )
        return jax.vmap(one)(params, starts)

    def cost(gains, starts, adjoint="autodiff"):
        r = rollouts(gains, starts, adjoint)
        return jnp.sum(r.q[..., :2] ** 2) + jnp.sum(jnp.cos(r.q[..., 2])) + jnp.sum(r.u**2), r

    def gradients(gains, starts):
        return [
            jax.value_and_grad(cost, (0, 1), has_aux=True)(gains, starts, adjoint)
            for adjoint in adjoints
        ]

    with jax.debug_nans(True):
        if scene.name in NOT_DIFFERENTIABLE:
            r = jax.jit(cost)(gains, starts)[1]
        else:
            results = jax.jit(gradients)(gains, starts)
            grads = [g for _, g in results]
            assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grads))
            _assert_same(grads, scene.label)
            r = results[0][0][1]
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.u)), scene.label
    heading = np.asarray(r.q[0, :, 2])
    assert np.any(heading < 0) and np.any(heading > 3.0)  # it crossed ±π
    assert np.max(np.abs(np.diff(np.unwrap(heading)))) < 0.5, scene.label  # no turn of 2π
    if scene.name not in NOT_DIFFERENTIABLE:
        assert np.max(np.abs(np.diff(np.asarray(r.u[0, :, 1])))) < 2.0, scene.label
    if scene.name not in NOT_DIFFERENTIABLE | {"moving_point"}:  # these lag or search
        ref = jax.vmap(Trajectory(_arc, params[1]).sample)(r.t)
        off = np.hypot(r.q[1, :, 0] - ref.x, r.q[1, :, 1] - ref.y)
        assert np.max(off) < 1e-2, scene.label  # Euler's chord error only (start offset 5 cm)
