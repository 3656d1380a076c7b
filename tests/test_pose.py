"""Control to a reference pose (book 3.2.3): the book's examples against independent NumPy
implementations, convergence from many starts, invariance, singular points, smooth → hard."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book
from diffwmr.controllers import make
from diffwmr.references import Pose

TS = 0.03


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def euler(q, v, w):
    return q + TS * np.array([v * np.cos(q[2]), v * np.sin(q[2]), w])


def run_numpy(q0, steps, law, wrap_heading=True, car_d=None):
    """Step-by-step rollout of ``law(q, k) -> (v, ω or α)``, the book's Euler loop."""
    q, qs, us = np.array(q0, float), [np.array(q0, float)], []
    for k in range(steps):
        v, w = law(q, k)
        us.append((v, w))
        if car_d is not None:
            w = v / car_d * np.tan(w)
        q = euler(q, v, w)
        if wrap_heading:
            q[2] = wrap(q[2])
        qs.append(q)
    return np.array(qs), np.array(us)


# --- the book's examples, reproduced by independent step-by-step NumPy code -----------------


def numpy_example_3_1():
    def law(q, k):
        D = math.hypot(4 - q[0], 4 - q[1])
        e = math.atan2(4 - q[1], 4 - q[0]) - q[2]  # not wrapped, as in the book
        return min(0.3 * D, 0.8), float(np.clip(0.2 * e, -np.pi / 4, np.pi / 4))

    return run_numpy((1, 0, -np.pi), 1001, law, wrap_heading=False, car_d=0.1)


def numpy_example_3_3():
    goal, r, d_tol = np.array([4.0, 4.0]), 0.5, 0.05
    target = goal - r * np.array([1.0, 0.0])
    phase = [0]

    def law(q, k):
        # as the book's code: this step reads the phase the previous steps set; the step that
        # first finds the point nearer than d_tol still steers to it and sets phase 1
        current = phase[0]
        if np.hypot(*(target - q[:2])) < d_tol:
            phase[0] = 1
        D = np.hypot(*(goal - q[:2]))
        if D < d_tol:
            return 0.0, 0.0
        if current == 0:
            e = wrap(math.atan2(target[1] - q[1], target[0] - q[0]) - q[2])
        else:
            e = wrap(0.0 - q[2])
        return 0.8 * D, 5 * e

    return run_numpy((1, 0, 100 * np.pi / 180), 501, law)


def numpy_example_3_4():
    r = 0.2

    def law(q, k):
        D = math.hypot(4 - q[0], 4 - q[1])
        phi_r = math.atan2(4 - q[1], 4 - q[0])
        alpha = wrap(phi_r - 0.0)
        beta = math.atan(r / D)
        if alpha < 0:
            beta = -beta
        target = phi_r + (alpha if abs(alpha) < abs(beta) else beta)
        return 0.8 * D, 5 * wrap(target - q[2])

    return run_numpy((1, 0, 100 * np.pi / 180), 501, law)


def cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def numpy_line_circle(q0, goal, K, R, zone, v_max, a_max, steps):
    """The line + circle law, built from explicit circle centres and tangent points."""
    G, f = np.array(goal[:2]), np.array([np.cos(goal[2]), np.sin(goal[2])])
    n = np.array([-f[1], f[0]])
    mem = {"v": 0.0, "braking": False}

    def law(q, k):
        S = q[:2]
        D = np.hypot(*(G - S))
        if D < v_max * TS:
            mem["braking"] = True
        if mem["braking"]:
            mem["v"] = max(mem["v"] - a_max * TS, 0.0)
            return mem["v"], 0.0
        v = mem["v"] = min(mem["v"] + a_max * TS, v_max)
        centres = [G + R * n, G - R * n]
        C = min(centres, key=lambda c: np.hypot(*(c - S)))
        ccw = C is centres[0]
        dist = np.hypot(*(C - S))
        if dist < zone / 2:  # on the arc recomputed through the robot: centre on the normal at G
            w = S - G
            rho = (w @ w) / (2 * (w @ n))  # signed radius, > 0 counter-clockwise
            Cs = G + rho * n
            radial = S - Cs
            tangent = np.sign(rho) * np.array([-radial[1], radial[0]])
            phi_tang = math.atan2(tangent[1], tangent[0])
            return v, v / rho + K * wrap(phi_tang - q[2])
        d = math.sqrt(dist * dist - R * R)
        a, psi = math.asin(R / dist), math.atan2(C[1] - S[1], C[0] - S[0])
        for U in (S + d * np.array([np.cos(psi + s * a), np.sin(psi + s * a)]) for s in (1, -1)):
            if cross(U - C, U - S) * (1 if ccw else -1) > 0:
                return v, K * wrap(math.atan2(U[1] - S[1], U[0] - S[0]) - q[2])
        raise AssertionError("no tangent matches the driving direction")

    return run_numpy(q0, steps, law)


NUMPY_EXAMPLES = {
    "3.1": numpy_example_3_1,
    "3.3": numpy_example_3_3,
    "3.4": numpy_example_3_4,
    "3.5": lambda: numpy_line_circle(
        (1, 0, 100 * np.pi / 180), (4, 4, 0), 20.0, 0.297, 0.6, 0.4, 5.0, 501
    ),
}


@pytest.mark.parametrize("num", sorted(NUMPY_EXAMPLES))
def test_book_example_matches_independent_numpy_implementation(num):
    setup = book.example(num)
    assert setup.dt == TS
    rollout = setup.run()
    q_ref, u_ref = NUMPY_EXAMPLES[num]()
    assert rollout.q.shape == q_ref.shape
    assert np.max(np.abs(np.asarray(rollout.q) - q_ref)) < 1e-9
    assert np.max(np.abs(np.asarray(rollout.u) - u_ref)) < 1e-9


def test_example_3_1_saturations_and_unwrapped_heading():
    setup = book.example("3.1")
    assert setup.steps == 1001 and setup.options["wrap_heading"] is False
    r = setup.run()
    u = np.asarray(r.u)
    assert np.isclose(u[:, 0].max(), 0.8) and np.isclose(np.abs(u[:, 1]).max(), np.pi / 4)
    assert np.hypot(*(np.asarray(r.q[-1, :2]) - 4.0)) < 0.01


@pytest.mark.parametrize("num,steps", [("3.3", 501), ("3.4", 501), ("3.5", 501)])
def test_pose_examples_reach_the_goal_pose(num, steps):
    setup = book.example(num)
    assert setup.steps == steps and setup.q0[2] == 100 * math.pi / 180
    q = np.asarray(setup.run().q[-1])
    assert np.hypot(q[0] - 4, q[1] - 4) < 0.05 and abs(wrap(q[2])) < 0.05


# --- convergence from many starts -----------------------------------------------------------

GOAL = Pose(0.5, -0.3, 0.7)


def starts(key, n, x_range, y_range, heading_range):
    """``n`` starts, uniform in the goal's frame: along/across its heading, relative heading."""
    kx, ky, kh = jax.random.split(key, 3)
    x = jax.random.uniform(kx, (n,), minval=x_range[0], maxval=x_range[1])
    y = jax.random.uniform(ky, (n,), minval=y_range[0], maxval=y_range[1])
    h = jax.random.uniform(kh, (n,), minval=heading_range[0], maxval=heading_range[1])
    c, s = math.cos(GOAL.phi), math.sin(GOAL.phi)
    return jnp.stack([GOAL.x + c * x - s * y, GOAL.y + s * x + c * y, GOAL.phi + h], -1)


def final_errors(rollout):
    q = np.asarray(rollout.q[:, -1])
    return np.hypot(q[:, 0] - GOAL.x, q[:, 1] - GOAL.y), np.abs(wrap(GOAL.phi - q[:, 2]))


AROUND = ((-3.0, 3.0), (-3.0, 3.0), (-np.pi, np.pi))
# where Example 3.3's law works: with the book's one-step-late switch to the goal heading, 1 and
# 4 (Ackermann) of 1000 starts at 1.5 … 1.6 m behind and 0.95 … 0.99 m beside the goal miss it
BEHIND = ((-3.0, -1.7), (-0.8, 0.8), (-np.pi / 3, np.pi / 3))
CASES = {
    # law, config, gains, start region, final D bound, final heading bound
    "reference_position": ("reference_position", {"upgraded": True}, {"D_stop": 0.02}, AROUND),
    "intermediate_point": ("intermediate_point", {}, {}, BEHIND),
    "intermediate_direction": ("intermediate_direction", {}, {}, AROUND),
    "line_circle": ("line_circle", {"dt": TS}, {}, AROUND),
}
BOUNDS = {  # final D; final heading error from starts > 0.3 m away and from all starts
    "reference_position": (0.02, None, None),
    "intermediate_point": (0.05, 1e-3, 1e-3),
    "intermediate_direction": (1e-6, 1e-3, 1e-3),
    "line_circle": (0.4 * TS, 0.06, 0.15),  # accuracy v_max Ts + braking run 0.35 Ts
}


@pytest.mark.parametrize("drive", ["diff", "ackermann"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_converges_from_1000_starts(case, drive):
    name, config, gains, region = CASES[case]
    if drive == "ackermann" and case == "intermediate_direction":
        region = ((-3.0, -1.0), (-1.5, 1.5), (-np.pi, np.pi))  # a car cannot turn on the spot
    ctrl = make(name, **config)
    model = dw.DiffDrive() if drive == "diff" else dw.Ackermann(d=0.1)
    q0 = starts(jax.random.key(0), 1000, *region)
    r = dw.simulate(model, ctrl, ctrl.default_gains._replace(**gains), q0, GOAL, dt=TS, steps=1001)
    D, e = final_errors(r)
    far = np.hypot(q0[:, 0] - GOAL.x, q0[:, 1] - GOAL.y) > 0.3
    D_max, e_far, e_all = BOUNDS[case]
    assert D.max() < D_max
    if drive == "ackermann" and e_far is not None:
        e_far *= 1.5
    if e_far is not None:
        assert e[far].max() < e_far and e.max() < e_all
    one = dw.simulate(
        model, ctrl, ctrl.default_gains._replace(**gains), q0[7], GOAL, dt=TS, steps=1001
    )
    assert np.allclose(one.q, r.q[7], atol=1e-12)  # vmap = loop


def test_intermediate_point_misses_the_goal_from_beside_it():
    """The book's law, faithfully: if phase 1 does not pass within d_tol of the goal, v = Kv D
    grows without bound — starts beside the goal expose it (why the convergence test starts
    behind the intermediate point)."""
    ctrl = make("intermediate_point")
    q0 = (0.4, -1.3, -0.67)
    r = dw.simulate(dw.DiffDrive(), ctrl, ctrl.default_gains, q0, GOAL, dt=TS, steps=1001)
    assert np.hypot(r.q[-1, 0] - GOAL.x, r.q[-1, 1] - GOAL.y) > 1e3


def test_upgraded_law_backs_up_when_the_goal_is_behind():
    goal, q0 = Pose(-1.0, 0.1), jnp.array([0.0, 0.0, 0.0])
    basic, upgraded = make("reference_position"), make("reference_position", upgraded=True)
    gains = basic.default_gains._replace(D_stop=0.01)
    rb = dw.simulate(dw.DiffDrive(), basic, gains, q0, goal, dt=TS, steps=300)
    ru = dw.simulate(dw.DiffDrive(), upgraded, gains, q0, goal, dt=TS, steps=300)
    assert np.all(np.asarray(ru.u[:, 0]) <= 0) and ru.u[0, 0] < 0  # reverses throughout
    assert np.max(np.abs(np.asarray(ru.q[:, 2]))) < 0.2  # never turns round
    assert np.max(np.abs(np.asarray(rb.q[:, 2]))) > 2.5  # the basic law turns round
    for r in (rb, ru):
        assert np.hypot(r.q[-1, 0] + 1.0, r.q[-1, 1] - 0.1) <= 0.01


def test_upgraded_ackermann_law_reverses_its_steering():
    ctrl = make("reference_position", drive="ackermann", upgraded=True)
    gains = ctrl.default_gains._replace(K1=1.0, K2=0.8, D_stop=0.02)
    q0 = starts(jax.random.key(1), 200, *AROUND)
    q0 = q0[np.hypot(q0[:, 0] - GOAL.x, q0[:, 1] - GOAL.y) > 0.5]  # a car cannot sidestep
    r = dw.simulate(dw.Ackermann(d=0.1), ctrl, gains, q0, GOAL, dt=TS, steps=1001)
    assert final_errors(r)[0].max() <= 0.02


def test_stop_radius_sends_zero_and_command_filter_is_the_actuator():
    ctrl = make("reference_position")
    K2, tau = 0.8, 0.5
    gains = ctrl.default_gains._replace(K2=K2, D_stop=0.3)
    act = dw.Actuator(tau=jnp.array([tau, 0.0]))
    r = dw.simulate(
        dw.DiffDrive(), ctrl, gains, jnp.zeros(3), Pose(2.0, 0.0), dt=TS, steps=400, actuator=act
    )
    a, x, v_f, xs, vs = math.exp(-TS / tau), 0.0, 0.0, [0.0], []
    for _ in range(400):  # τ v̇* + v* = v, exactly discretised; v = K2 D outside the stop radius
        v = K2 * (2.0 - x) if 2.0 - x > 0.3 else 0.0
        v_f = a * v_f + (1 - a) * v
        x += TS * v_f
        vs.append(v_f)
        xs.append(x)
    assert np.allclose(r.u[:, 0], vs, atol=1e-12) and np.allclose(r.q[:, 0], xs, atol=1e-12)
    assert np.all(r.u[:, 1] == 0.0)


# --- invariance, singular points, gradients -------------------------------------------------


def transform(q, theta, b):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack(
        [
            c * q[..., 0] - s * q[..., 1] + b[0],
            s * q[..., 0] + c * q[..., 1] + b[1],
            q[..., 2] + theta,
        ],
        -1,
    )


@pytest.mark.parametrize(
    "name,config",
    [
        ("reference_position", {"upgraded": True}),
        ("intermediate_point", {}),
        ("intermediate_direction", {}),
        ("line_circle", {"dt": TS}),
    ],
)
def test_rotating_and_translating_the_scene_moves_the_trajectory_alike(name, config):
    ctrl = make(name, **config)
    theta, b = 2.1, jnp.array([-3.0, 1.5])
    q0, goal = jnp.array([1.0, 0.0, 100 * math.pi / 180]), jnp.array([4.0, 4.0, 0.0])
    r = dw.simulate(dw.DiffDrive(), ctrl, ctrl.default_gains, q0, Pose(*goal), dt=TS, steps=501)
    moved = transform(goal, theta, b)
    rt = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains,
        transform(q0, theta, b),
        Pose(*moved),
        dt=TS,
        steps=501,
    )
    expected = transform(r.q, theta, b)
    assert np.max(np.abs(rt.q[:, :2] - expected[:, :2])) < 1e-9
    assert np.max(np.abs(wrap(np.asarray(rt.q[:, 2] - expected[:, 2])))) < 1e-9
    assert np.allclose(rt.u, r.u, atol=1e-9)


ALL_LAWS = [
    ("reference_position", {}),
    ("reference_position", {"upgraded": True}),
    ("reference_position", {"drive": "ackermann", "upgraded": True}),
    ("reference_position", {"upgraded": True, "temperature": 0.1}),
    ("intermediate_point", {}),
    ("intermediate_point", {"temperature": 0.1}),
    ("intermediate_direction", {}),
    ("intermediate_direction", {"temperature": 0.1}),
    ("line_circle", {"dt": TS}),
    ("line_circle", {"dt": TS, "temperature": 0.1}),
]


@pytest.mark.parametrize("name,config", ALL_LAWS)
def test_finite_command_and_gradient_exactly_at_the_goal(name, config):
    ctrl = make(name, **config)
    goal = Pose(4.0, 4.0, 0.3)
    q = jnp.array([4.0, 4.0, 1.0])
    state = ctrl.init(ctrl.default_gains, q, goal)

    def f(q, gains):
        u, new_state = ctrl.step(gains, state, q, goal, 0.0)
        return jnp.sum(u) + sum(jnp.sum(x) for x in jax.tree.leaves(new_state))

    value = f(q, ctrl.default_gains)
    g_q, g_gains = jax.grad(f, argnums=(0, 1))(q, ctrl.default_gains)
    assert np.isfinite(value) and np.all(np.isfinite(g_q))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g_gains))


def test_smooth_intermediate_point_gradient_sees_r_and_d_tol(fd):
    hard, smooth = make("intermediate_point"), make("intermediate_point", temperature=0.02)
    q0 = jnp.array([1.0, 0.0, 100 * math.pi / 180])

    def cost(ctrl):
        def f(p):
            gains = ctrl.default_gains._replace(r=p[0], d_tol=p[1])
            r = dw.simulate(dw.DiffDrive(), ctrl, gains, q0, Pose(4.0, 4.0, 0.0), dt=TS, steps=300)
            return jnp.sum((r.q[-1, :2] - 4.0) ** 2) + wrap_j(r.q[-1, 2]) ** 2

        return f

    p = jnp.array([0.5, 0.05])
    g_hard = jax.grad(cost(hard))(p)
    assert g_hard[1] == 0.0  # the hard law's d_tol only enters through comparisons
    g = jax.grad(cost(smooth))(p)
    assert np.all(np.abs(g) > 1e-6)
    assert np.allclose(g, fd(cost(smooth), p), rtol=1e-4, atol=1e-8)


def wrap_j(a):
    return dw.wrap_angle(a)


SMOOTH_CASES = [
    ("3.3", "intermediate_point", {}),
    ("3.4", "intermediate_direction", {}),
    ("3.5", "line_circle", {"dt": TS}),
]


@pytest.mark.parametrize("num,name,config", SMOOTH_CASES)
def test_smooth_law_tends_to_the_hard_law(num, name, config):
    setup = book.example(num)
    hard = np.asarray(setup.run().q)
    errors = []
    for temperature in (1e-2, 1e-4, 1e-7):
        smooth = setup._replace(controller=make(name, temperature=temperature, **config))
        errors.append(np.max(np.abs(np.asarray(smooth.run().q) - hard)))
    assert errors[0] > errors[2] and errors[1] >= errors[2]
    assert errors[2] < 1e-6


def test_smooth_upgraded_law_tends_to_the_hard_law():
    q0, goal = jnp.array([0.0, 0.0, 0.3]), Pose(-1.0, 0.4)
    hard = make("reference_position", upgraded=True)
    gains = hard.default_gains._replace(D_stop=0.02)
    r_hard = dw.simulate(dw.DiffDrive(), hard, gains, q0, goal, dt=TS, steps=300)
    errors = []
    for temperature in (1e-2, 1e-7):
        smooth = make("reference_position", upgraded=True, temperature=temperature)
        r = dw.simulate(dw.DiffDrive(), smooth, gains, q0, goal, dt=TS, steps=300)
        errors.append(np.max(np.abs(np.asarray(r.q - r_hard.q))))
    assert errors[1] < 1e-6 < errors[0]


@pytest.mark.parametrize(
    "name,config,field,value",
    [
        ("reference_position", {}, "K1", -1.0),
        ("reference_position", {}, "D_stop", -0.1),
        ("intermediate_point", {}, "d_tol", 0.0),
        ("intermediate_direction", {}, "r", -0.2),
        ("line_circle", {"dt": TS}, "a_max", -5.0),
        ("line_circle", {"dt": TS}, "curve_zone", 0.5),
    ],
)
def test_check_names_the_bad_gain(name, config, field, value):
    ctrl = make(name, **config)
    bad = ctrl.default_gains._replace(**{field: value})
    with pytest.raises(ValueError, match=f"gain {field} must be"):
        ctrl.check(bad)
    with pytest.raises(ValueError, match=f"gain {field} must be"):
        dw.simulate(dw.DiffDrive(), ctrl, bad, jnp.zeros(3), Pose(1.0, 1.0), dt=TS, steps=2)


def test_bad_temperature_is_refused():
    with pytest.raises(ValueError, match="temperature must be None"):
        make("intermediate_point", temperature=0.0)
