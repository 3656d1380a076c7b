"""Properties every book example must have, whatever its law (issue 9).

New examples are picked up automatically from ``diffwmr.book.EXAMPLES``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book
from diffwmr.references import Pose, Trajectory, Waypoints
from diffwmr.simulate import Rollout

STOCHASTIC, STOCHASTIC_TOL = ("3.14", "3.15"), 2e-3


def rollout_examples():
    return sorted(book.EXAMPLES, key=lambda n: tuple(map(int, n.split("."))))


def rotate(theta, xy):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


def moved_reference(ref, theta, shift):
    """The same reference seen after rotating the plane by ``theta`` and shifting it."""
    if isinstance(ref, Pose):
        x, y = rotate(theta, jnp.array([ref.x, ref.y])) + shift
        return Pose(x, y, ref.phi + theta)
    if isinstance(ref, Waypoints):
        return Waypoints(jax.vmap(lambda p: rotate(theta, p) + shift)(jnp.asarray(ref.points)))
    return Trajectory(lambda t: tuple(rotate(theta, jnp.stack(ref.position(t))) + shift))


@pytest.mark.parametrize("num", rollout_examples())
def test_example_is_finite_in_value_and_gradient_under_debug_nans(num):
    setup = book.example(num)
    leaves = [
        x
        for x in jax.tree_util.tree_leaves(setup.gains)
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
    ]
    with jax.debug_nans(True):
        r = setup.run()
        assert isinstance(r, Rollout) and r.q.shape == (setup.steps + 1, 3)
        assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.u))
        if leaves:
            grads = jax.grad(lambda g: jnp.sum(setup.run(gains=g).q[:, :2] ** 2))(setup.gains)
            assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(grads))


@pytest.mark.parametrize("num", rollout_examples())
def test_example_is_equivariant_to_moving_the_whole_scene(num):
    setup = book.example(num)
    theta, shift = 0.7, jnp.array([-1.3, 2.1])
    q0 = jnp.asarray(setup.q0, float)
    q0_moved = jnp.concatenate([rotate(theta, q0[:2]) + shift, q0[2:] + theta])
    base = setup.run()
    moved = setup.run(q0=q0_moved, reference=moved_reference(setup.reference, theta, shift))
    expected_xy = jax.vmap(lambda p: rotate(theta, p) + shift)(base.q[:, :2])
    # A swarm's pick among near-equal particles follows rounding, so the PSO laws are
    # equivariant only to their optimisation accuracy (measured: 0.64 mm at worst for 3.14).
    atol = STOCHASTIC_TOL if num in STOCHASTIC else 1e-6
    assert np.allclose(moved.q[:, :2], expected_xy, atol=atol), num
    assert np.allclose(np.cos(moved.q[:, 2] - base.q[:, 2] - theta), 1.0, atol=atol), num
    assert np.allclose(moved.u, base.u, atol=100 * atol), num


def old_contract(setup):
    """The example with its law run on the old contract: the rollout stacks the pose to a
    (3,) array for the law, and the law answers with a (2,) command array."""
    return setup._replace(controller=setup.controller._replace(pose="array"))


@pytest.mark.parametrize("num", rollout_examples())
def test_structure_of_arrays_contract_gives_the_old_contracts_trajectory_bit_for_bit(num):
    """Issue 28: a law of the new contract (``Controller.pose == "soa"``) sees its pose as a
    Posture of scalars; same operations in the same order, so the same bits, float64."""
    setup = book.example(num)
    if setup.controller.pose != "soa":
        pytest.skip(f"{setup.controller.name} keeps the old contract")
    new, old = setup.run(), old_contract(setup).run()
    np.testing.assert_array_equal(new.q, old.q)
    np.testing.assert_array_equal(new.u, old.u)

