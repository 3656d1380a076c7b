"""The structure-of-arrays contract of the rollout's hot path (issue 28, diffwmr.layout):
models, the actuator and the laws answer a Posture/Command with one, an array with an array,
the same bits either way; functions of the old contract (a user's law, model, accumulator)
still run, given arrays."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import actuators
from diffwmr.actuators import Actuator
from diffwmr.controllers import Controller, make
from diffwmr.layout import Command, Posture
from diffwmr.models import Ackermann, DiffDrive, WheelMismatch
from diffwmr.references import FigureEight
from tests.laws import FIRST

Q = jnp.array([0.3, -1.2, 2.9])
U = jnp.array([0.7, -1.9])
POSTURE, COMMAND = Posture(*Q), Command(*U)
CAR = Ackermann(d=0.1, alpha_max=math.pi / 4, speed_scale=1.1, steer_gain=0.9, steer_offset=0.01)
DRIVES = [DiffDrive(), WheelMismatch(DiffDrive(), DiffDrive(L=0.21, r_right=0.031)), CAR]


def same(soa, array, kind):
    """``soa`` is a ``kind`` of scalars holding exactly the entries of ``array``."""
    assert isinstance(soa, kind) and all(jnp.shape(c) == () for c in soa)
    np.testing.assert_array_equal(jnp.stack(soa), array)


@pytest.mark.parametrize("model", DRIVES, ids=lambda m: type(m).__name__)
def test_a_model_answers_in_the_layout_it_is_given(model):
    derivative = model.derivative(Q, U)
    assert derivative.shape == (3,)
    same(model.derivative(POSTURE, COMMAND), derivative, Posture)
    for method in (model.limit, model.from_unicycle):
        array = method(U)
        assert jnp.shape(array) == (2,)
        same(method(COMMAND), array, Command)


def test_the_actuator_answers_in_the_layout_it_is_given():
    actuator = actuators.resolve(
        Actuator(u_max=jnp.array([0.5, 1.5]), rate_max=jnp.array([2.0, 9.0]),
                 tau=jnp.array([0.05, 0.1]), delay=1)
    )  # fmt: skip
    state = actuators.init(actuator, jnp.array([0.1, -0.2]))
    array, state_a = actuators.apply(actuator, state, U, 0.03)
    soa, state_s = actuators.apply(actuator, state, COMMAND, 0.03)
    assert array.shape == (2,)
    same(soa, array, Command)
    for a, b in zip(jax.tree_util.tree_leaves(state_a), jax.tree_util.tree_leaves(state_s)):
        np.testing.assert_array_equal(a, b)


def test_a_law_of_the_new_contract_still_takes_and_gives_arrays():
    law = make("linear_tracking")
    assert law.pose == "soa"
    u, _ = law.step(law.default_gains, None, Q, FigureEight(), 1.3)
    assert u.shape == (2,)
    soa, _ = law.step(law.default_gains, None, POSTURE, FigureEight(), 1.3)
    same(soa, u, Command)


#: The laws ported last (issue 28, item 1): each law's own step, given the pose both ways.
PORTED_LAST = ("line_segments", "fuzzy_tracking", "residual", "mpc_tracking", "pso_tracking")


@pytest.mark.parametrize("name", PORTED_LAST)
def test_a_ported_law_answers_a_posture_with_the_bits_of_its_array_answer(name):
    scene = FIRST[name]
    law = scene.controller()
    assert law.pose == "soa"
    gains = law.default_gains
    state = law.init(gains, Q, scene.reference)
    u, state_a = law.step(gains, state, Q, scene.reference, 1.3)
    assert jnp.shape(u) == (2,)
    soa, state_s = law.step(gains, state, POSTURE, scene.reference, 1.3)
    same(soa, u, Command)
    for a, b in zip(jax.tree_util.tree_leaves(state_a), jax.tree_util.tree_leaves(state_s)):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):  # the swarm's key
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["fuzzy_tracking", "residual"])
def test_a_law_without_a_book_example_gives_the_old_contracts_trajectory_bit_for_bit(name):
    """What tests/test_book_examples.py checks of the book examples' laws, for the ported
    laws no book example runs."""
    law = FIRST[name].controller()
    assert law.pose == "soa"
    gains = law.default_gains
    if name == "residual":  # an MLP that moves the command (a fresh one adds exactly 0)
        weights = gains.weights + 0.05 * jnp.sin(jnp.arange(gains.weights.size))
        gains = gains._replace(weights=weights)
    new, old = run(law, gains), run(law._replace(pose="array"), gains)
    np.testing.assert_array_equal(new.q, old.q)
    np.testing.assert_array_equal(new.u, old.u)


def run(controller, gains=None, **options):
    gains = controller.default_gains if gains is None else gains
    return dw.simulate(DiffDrive(), controller, gains, (1.1, 0.8, 0.1),
                       FigureEight(), dt=0.033, steps=30, **options)  # fmt: skip


def test_a_law_of_the_old_contract_runs_through_the_adapter():
    """A hand-built law (``pose="array"``, the default) gets a (3,) array and may answer
    with a (2,) array or a list: the same rollout, bit for bit, as the law on the new one."""
    law = make("linear_tracking")

    def step(gains, state, q, reference, t):
        assert q.shape == (3,)  # the old contract: an array (a Posture has no shape)
        u, state = law.step(gains, state, q, reference, t)
        return [u[0], u[1]], state

    old = Controller(law.init, step, law.default_gains)
    assert old.pose == "array"
    for a, b in zip(run(old), run(law)):
        np.testing.assert_array_equal(a, b)


class OldDrive(NamedTuple):
    """A user's model of the old contract: (3,) and (2,) arrays only."""

    L: float = 0.2
    r: float = 0.03

    command = "unicycle"

    def derivative(self, q, u):
        assert q.shape == (3,) and u.shape == (2,)
        return DiffDrive(self.L, self.r).derivative(q, u)

    def limit(self, u):
        return jnp.stack([u[0], u[1]])

    def from_unicycle(self, u):
        return u


class FinalHeading(NamedTuple):
    """A user's accumulator of the old contract: the last pose's heading, from arrays."""

    def init(self, reference, t0, q0):
        return jnp.zeros_like(q0[2])

    def update(self, acc, reference, k, t, q, u):
        assert q.shape == (3,) and u.shape == (2,)
        return q[2]

    def result(self, acc, dt):
        return acc


def test_a_model_and_an_accumulator_of_the_old_contract_get_arrays():
    law = make("linear_tracking")
    args = (law, law.default_gains, (1.1, 0.8, 0.1), FigureEight())
    options = dict(dt=0.033, steps=30)
    old = dw.simulate(OldDrive(), *args, **options)
    for a, b in zip(old, dw.simulate(DiffDrive(), *args, **options)):
        np.testing.assert_array_equal(a, b)
    summary = dw.simulate(DiffDrive(), *args, accumulate=FinalHeading(), **options)
    np.testing.assert_array_equal(summary.value, old.q[-1, 2])


def test_a_bad_pose_layout_is_refused_by_name():
    with pytest.raises(ValueError, match="Controller.pose"):
        run(make("linear_tracking")._replace(pose="aos"))
