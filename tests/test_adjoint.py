"""Reverse mode through ``simulate(..., adjoint="recompute")`` (issue 14): the custom adjoint
equals forward mode (plain scan) to 1e-10 and central finite differences, for every book
example and every differentiable argument at once (gains, model, start, reference,
actuator), on whole rollouts and on accumulated totals, with and without blocks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.actuators import Actuator
from diffwmr.controllers import make
from diffwmr.references import FigureEight
from tests.laws import NOT_DIFFERENTIABLE, SCENES, TS

HORIZON = 40  # steps: enough to leave the start, short enough to compile and run fast
H = 1e-6  # central finite-difference step along a unit direction


# A swarm's pick among particles (3.14, 3.15) is piecewise constant in its inputs: its
# derivative is exact (reverse = forward mode) but not the limit of differences.
NOT_DIFFERENCEABLE = ("3.14", "3.15")
# Every kind of argument in the default suite: a pose law (3.3), waypoints as the reference's
# parameters (3.6), a car (3.7), and trajectory tracking (3.9, in the tests of totals and
# blocks below); all examples with ``-m slow`` (each compiles its own law: ≈ 4–30 s apiece
# on 2 cores).
FAST = ("3.3", "3.6", "3.7")


def setups():
    nums = sorted(book.EXAMPLES, key=lambda n: tuple(map(int, n.split("."))))
    return [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in nums]


def arguments(setup):
    """Every differentiable argument of the example, plus a first-order actuator. The start
    is moved off the book's by a few cm: some examples start exactly on a singular point of
    their law (3.7: the goal exactly abeam), where the loss jumps and differences fail."""
    return dict(
        gains=setup.gains,
        model=setup.model,
        q0=jnp.asarray(setup.q0, float) + jnp.array([0.013, -0.021, 0.037]),
        reference=setup.reference,
        actuator=Actuator(tau=jnp.array([0.05, 0.08])),
    )


def flat(args):
    """``(x, rebuild)``: the floating-point leaves of ``args`` as one vector; the others
    (flags such as a reference's direction) stay fixed."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    is_float = [jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in leaves]
    x, unravel = ravel_pytree([jnp.asarray(v, float) for v, f in zip(leaves, is_float) if f])

    def rebuild(x):
        it = iter(unravel(x))
        return treedef.unflatten([next(it) if f else v for v, f in zip(leaves, is_float)])

    return x, rebuild


def rollout_loss(setup, rebuild, adjoint, accumulate=None, block=None):
    """A smooth function of the whole rollout (or of all its accumulated totals)."""

    def loss(x):
        a = rebuild(x)
        out = dw.simulate(
            a["model"], setup.controller, a["gains"], a["q0"], a["reference"], dt=setup.dt,
            steps=HORIZON, actuator=a["actuator"], adjoint=adjoint, accumulate=accumulate,
            checkpoint_every=block, **setup.options,
        )  # fmt: skip
        if accumulate is not None:
            floats = [
                t for t in out.value if t is not None and jnp.issubdtype(t.dtype, jnp.floating)
            ]
            return sum(jnp.sum(t) for t in floats)
        return jnp.sum(out.q[:, :2] ** 2) + jnp.sum(jnp.sin(out.q[:, 2])) + jnp.sum(out.u**2)

    return loss


def checks(loss_reverse, loss_forward):
    """One compiled program: the loss and its reverse gradient (custom adjoint), and the
    forward-mode gradient (plain scan, ``jacfwd``)."""

    def run(x):
        return *jax.value_and_grad(loss_reverse)(x), jax.jacfwd(loss_forward)(x)

    return jax.jit(run)


def assert_gradients(run, x, label, fd_rtol=1e-6, differences=True):
    """Reverse = forward mode to 1e-10 of the largest entry; reverse along a random unit
    direction = the central difference of the loss along it (evaluated by ``run`` too)."""
    v = np.random.default_rng(0).normal(size=x.shape)
    v = jnp.asarray(v / np.linalg.norm(v))
    value, reverse, forward = run(x)
    assert np.isfinite(value) and np.all(np.isfinite(reverse)), label
    scale = np.max(np.abs(forward))
    np.testing.assert_allclose(reverse, forward, rtol=0, atol=1e-10 * scale, err_msg=label)
    if not differences:
        return
    central = (run(x + H * v)[0] - run(x - H * v)[0]) / (2 * H)
    assert abs(float(reverse @ v) - central) <= fd_rtol * scale, label


@pytest.mark.parametrize("num", setups())
def test_reverse_equals_forward_mode_and_finite_differences_on_every_book_example(num):
    setup = book.example(num)
    x, rebuild = flat(arguments(setup))
    run = checks(
        rollout_loss(setup, rebuild, "recompute"), rollout_loss(setup, rebuild, "autodiff")
    )
    assert_gradients(run, x, num, differences=num not in NOT_DIFFERENCEABLE)


@pytest.fixture(scope="module")
def tracking():
    """Book Example 3.9 (linear tracking on the figure eight): arguments and rebuild."""
    setup = book.example("3.9")
    return setup, *flat(arguments(setup))


TOTALS = metrics.Running(fields=("ise_position", "itae_heading", "max_error", "effort"))


@pytest.mark.parametrize("accumulate, block", [(TOTALS, 7), (None, 7)])
def test_accumulated_totals_and_blocks(tracking, accumulate, block):
    """Accumulated totals (a sum, a time-weighted sum, a running maximum, the effort) and
    the whole rollout through the custom adjoint in blocks of 7 steps (5 blocks and a tail
    of 5); unblocked, the book examples above cover it."""
    setup, x, rebuild = tracking
    run = checks(
        rollout_loss(setup, rebuild, "recompute", accumulate, block),
        rollout_loss(setup, rebuild, "autodiff", accumulate),
    )
    assert_gradients(run, x, f"accumulate={accumulate}, block={block}")


def test_vjp_of_a_batched_rollout_equals_the_plain_adjoint():
    """``jax.vjp`` of the Rollout itself (cotangents on ``q`` and ``u``), batched starts."""
    ctrl = make("linear_tracking")
    q0 = jnp.array([[1.1, 0.8, 0.1], [1.0, 0.9, -0.3], [1.3, 0.7, 2.9]])

    def rollout(gains, q0, adjoint):
        r = dw.simulate(dw.DiffDrive(), ctrl, gains, q0, FigureEight(), dt=0.033, steps=HORIZON,
                        adjoint=adjoint)  # fmt: skip
        return r.q, r.u

    rng = np.random.default_rng(1)
    ct = (
        jnp.asarray(rng.normal(size=(3, HORIZON + 1, 3))),
        jnp.asarray(rng.normal(size=(3, HORIZON, 2))),
    )

    def both(gains, q0):
        out = []
        for adjoint in ("recompute", "autodiff"):
            primal, vjp = jax.vjp(lambda g, q: rollout(g, q, adjoint), gains, q0)
            out.append((primal, vjp(ct)))
        return out

    (p_new, g_new), (p_old, g_old) = jax.jit(both)(ctrl.default_gains, q0)
    for a, b in zip(
        jax.tree_util.tree_leaves((p_new, g_new)), jax.tree_util.tree_leaves((p_old, g_old))
    ):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_new_gains_do_not_recompile(tracking):
    setup, x, rebuild = tracking
    grad = jax.jit(jax.grad(rollout_loss(setup, rebuild, "recompute")))
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, _secs, **kw: compiles.append(event) if "backend_compile" in event else None
    )
    x_new = x * 1.01
    g1 = grad(x)
    compiles.clear()
    g2 = grad(x_new)
    assert compiles == [] and not np.allclose(g1, g2)


def test_forward_mode_through_the_custom_adjoint_is_refused_and_bad_adjoints_too():
    ctrl = make("linear_tracking")

    def final_x(zeta, adjoint):
        gains = ctrl.default_gains._replace(zeta=zeta)
        r = dw.simulate(dw.DiffDrive(), ctrl, gains, (1.1, 0.8, 0.0), FigureEight(), dt=0.033,
                        steps=5, adjoint=adjoint)  # fmt: skip
        return r.q[-1, 0]

    assert np.isfinite(jax.jvp(lambda z: final_x(z, "autodiff"), (0.9,), (1.0,))[1])
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda z: final_x(z, "recompute"), (0.9,), (1.0,))
    with pytest.raises(ValueError, match="adjoint must be one of"):
        final_x(0.9, "backsolve")


def test_noise_delay_and_saturation_through_the_custom_adjoint():
    """Integer and key leaves (a delay queue, a PRNG key) and clipped commands: the custom
    adjoint equals the plain one."""
    ctrl = make("linear_tracking")
    noise = dw.Noise(
        measurement=jnp.array([0.01, 0.01, 0.02]),
        slip=jnp.array([0.05, 0.05]),
        process=jnp.array([0.01, 0.01, 0.01]),
    )
    actuator = Actuator(delay=2, u_max=jnp.array([0.5, 2.0]))
    q0 = jnp.array([[1.1, 0.8, 0.1], [1.0, 0.7, 0.0]])

    def loss(gains, adjoint):
        r = dw.simulate(dw.DiffDrive(), ctrl, gains, q0, FigureEight(), dt=0.033, steps=HORIZON,
                        noise=noise, key=jax.random.key(3), actuator=actuator,
                        adjoint=adjoint)  # fmt: skip
        return jnp.sum(r.q**2) + jnp.sum(r.u**2)

    grads = jax.jit(lambda g: [jax.grad(loss)(g, a) for a in ("recompute", "autodiff")])(
        ctrl.default_gains
    )
    np.testing.assert_allclose(np.array(grads[0]), np.array(grads[1]), rtol=1e-10)
    assert np.all(np.array(grads[0]) != 0)


# Laws of the structure-of-arrays contract (``Controller.pose == "soa"``, issue 28): every
# scene of tests/laws.py whose law declares it, each law's derivative through the Posture and
# Command it is now given. The default suite runs one scene of each kind of law (a tracking
# law with feedforward and a car, a pose law with a latch, a discrete law with a state); the
# others with ``-m slow``.
FAST_SOA = ("moving_point", "intermediate_point", "feedback_linearization")


def soa_scenes():
    seen, out = set(), []
    for scene in SCENES:
        if scene.controller().pose != "soa" or scene.name in NOT_DIFFERENTIABLE:
            continue
        fast = scene.name in FAST_SOA and scene.name not in seen
        seen.add(scene.name)
        marks = () if fast else (pytest.mark.slow,)
        out.append(pytest.param(scene, id=scene.label, marks=marks))
    return out


@pytest.mark.parametrize("scene", soa_scenes())
def test_reverse_equals_forward_mode_and_finite_differences_for_every_soa_law(scene):
    ctrl = scene.controller()
    start = jnp.asarray(scene.q0, float) + jnp.array([0.013, -0.021, 0.037])
    x, rebuild = flat(dict(gains=ctrl.default_gains, q0=start))

    def loss(adjoint):
        def f(x):
            a = rebuild(x)
            r = dw.simulate(scene.model, ctrl, a["gains"], a["q0"], scene.reference, dt=TS,
                            steps=HORIZON, adjoint=adjoint)  # fmt: skip
            return jnp.sum(r.q[:, :2] ** 2) + jnp.sum(jnp.sin(r.q[:, 2])) + jnp.sum(r.u**2)

        return f

    assert_gradients(checks(loss("recompute"), loss("autodiff")), x, scene.label)
