"""Scenario distributions: per-index reproducibility, spreads, mismatch, delay, process noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book
from diffwmr.actuators import Delay
from diffwmr.controllers import make
from diffwmr.references import Pose
from diffwmr.scenarios import (
    ScenarioSpec,
    WheelMismatch,
    sample,
    sample_one,
    simulate_scenario,
)

SETUP = book.example("3.9")._replace(steps=40)
SPEC = ScenarioSpec(
    q0_box=(0.1, 0.2, 0.3),
    q0_std=(0.01, 0.0, 0.0),
    measurement_std=(0.01, 0.01, 0.02),
    slip_std=(0.05, 0.05),
    process_std=(0.01, 0.01, 0.01),
    mismatch={"L": 0.1, "r": 0.05},
    delay=(0, 3),
    actuator=dw.Actuator(u_max=(1.0, 15.0)),
    reference={"x0": 0.05, "ax": 0.1},
)


def _leaves(tree):
    tree = tree._replace(key=jax.random.key_data(tree.key))
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_scenario_i_is_the_same_in_any_batch():
    whole = sample(SPEC, SETUP, seed=3, n=12)
    part = sample(SPEC, SETUP, seed=3, n=5, start=7)
    one = jax.jit(lambda i: sample_one(SPEC, SETUP, 3, i))(9)
    for w, p, o in zip(_leaves(whole), _leaves(part), _leaves(one)):
        np.testing.assert_array_equal(w[7:], p)
        np.testing.assert_array_equal(w[9], o)
    other = sample(SPEC, SETUP, seed=4, n=12)
    assert not np.allclose(whole.q0, other.q0)


def test_spreads_stay_in_their_ranges_and_touch_only_named_fields():
    s = sample(SPEC._replace(q0_std=(0.0, 0.0, 0.0)), SETUP, seed=0, n=400)
    dq = np.asarray(s.q0) - np.asarray(SETUP.q0)
    assert np.all(np.abs(dq) <= np.array([0.1, 0.2, 0.3])) and np.all(dq.std(0) > 0.03)
    nominal, plant = s.model.nominal, s.model.plant
    assert isinstance(s.model, WheelMismatch)
    np.testing.assert_array_equal(nominal.L, SETUP.model.L)
    rel_L = np.asarray(plant.L) / SETUP.model.L - 1
    rel_r = np.asarray(plant.r) / SETUP.model.r - 1
    assert np.abs(rel_L).max() <= 0.1 and np.abs(rel_L).max() > 0.09
    assert np.abs(rel_r).max() <= 0.05 and np.abs(rel_r).max() > 0.045
    ref = SETUP.reference
    assert np.abs(np.asarray(s.reference.x0) - ref.x0).max() <= 0.05
    np.testing.assert_array_equal(s.reference.y0, ref.y0)  # not named: untouched
    steps = np.asarray(s.actuator.delay.steps)
    assert set(steps.tolist()) == {0, 1, 2, 3} and s.actuator.delay.max_steps == 3
    np.testing.assert_array_equal(s.actuator.u_max[0], [1.0, 15.0])


def test_wheel_mismatch_closed_form():
    nominal = dw.DiffDrive(L=0.2, r=0.03)
    plant = dw.DiffDrive(L=0.25, r=0.033)
    u = jnp.array([0.4, 1.5])
    q = jnp.array([0.0, 0.0, 0.3])
    # wheel rates from the nominal model, motion from the plant's wheels
    wr = (u[0] + u[1] * 0.1) / 0.03
    wl = (u[0] - u[1] * 0.1) / 0.03
    v, omega = 0.033 * (wr + wl) / 2, 0.033 * (wr - wl) / 0.25
    expected = [v * np.cos(0.3), v * np.sin(0.3), omega]
    np.testing.assert_allclose(WheelMismatch(nominal, plant).derivative(q, u), expected, rtol=1e-12)
    np.testing.assert_allclose(
        WheelMismatch(nominal, nominal).derivative(q, u), nominal.derivative(q, u), rtol=1e-12
    )


def test_delay_shifts_the_commands_and_vmaps_like_a_loop():
    ctrl = make("constant")
    run = lambda act: (
        dw.simulate(
            dw.DiffDrive(),
            ctrl,
            ctrl.default_gains,
            jnp.zeros(3),
            Pose(),
            dt=0.1,
            steps=8,
            actuator=act,
        ).u
    )
    plain = run(None)
    for d in range(4):
        u = run(dw.Actuator(delay=d))
        np.testing.assert_array_equal(u[:d], 0.0)
        np.testing.assert_array_equal(u[d:], plain[: 8 - d])
    batched = jax.vmap(lambda d: run(dw.Actuator(delay=Delay(d, 3))))(jnp.arange(4))
    for d in range(4):
        np.testing.assert_array_equal(batched[d], run(dw.Actuator(delay=d)))
    with pytest.raises(ValueError, match=r"delay must be an integer in \[0, 2\]"):
        run(dw.Actuator(delay=Delay(3, 2)))


def test_the_spec_actuators_own_delay_acts_unless_the_spec_draws_one():
    """A spec's ``actuator`` replaces the set-up's whole, its delay included; ``delay=(lo,
    hi)`` replaces that delay."""
    limits = dict(u_max=(1.0, 15.0))
    delayed = sample_one(ScenarioSpec(actuator=dw.Actuator(**limits, delay=3)), SETUP, 0, 0)
    drawn = sample_one(ScenarioSpec(actuator=dw.Actuator(**limits), delay=(3, 3)), SETUP, 0, 0)
    run = lambda scenario: simulate_scenario(SETUP, SETUP.gains, scenario).u
    np.testing.assert_array_equal(run(delayed), run(drawn))
    assert not np.array_equal(run(delayed), run(sample_one(ScenarioSpec(), SETUP, 0, 0)))
    spec = ScenarioSpec(actuator=dw.Actuator(**limits, delay=5), delay=(3, 3))
    np.testing.assert_array_equal(run(sample_one(spec, SETUP, 0, 0)), run(drawn))


def test_process_noise_spreads_like_brownian_motion():
    ctrl = make("constant")
    noise = dw.Noise(process=jnp.array([0.2, 0.1, 0.0]))
    T, dt = 2.0, 0.05

    def final(key):
        r = dw.simulate(
            dw.DiffDrive(),
            ctrl,
            ctrl.default_gains._replace(v=0.0, omega=0.0),
            jnp.zeros(3),
            Pose(),
            dt=dt,
            steps=int(T / dt),
            noise=noise,
            key=key,
        )
        return r.q[-1]

    q = jax.vmap(final)(jax.random.split(jax.random.key(0), 4000))
    std = np.asarray(q).std(0)
    np.testing.assert_allclose(std[:2], np.array([0.2, 0.1]) * np.sqrt(T), rtol=0.06)
    assert std[2] == 0.0


def test_simulate_scenario_uses_the_scenario_plant_reference_and_actuator():
    batch = sample(SPEC, SETUP, seed=1, n=4)
    rollouts = jax.vmap(lambda s: simulate_scenario(SETUP, SETUP.gains, s))(batch)
    for i in range(4):
        s = jax.tree_util.tree_map(lambda x, i=i: x[i], batch)
        direct = dw.simulate(
            s.model,
            SETUP.controller,
            SETUP.gains,
            s.q0,
            s.reference,
            dt=SETUP.dt,
            steps=SETUP.steps,
            actuator=s.actuator,
            controller_model=SETUP.model,
            noise=s.noise,
            key=s.key,
        )
        np.testing.assert_allclose(rollouts.q[i], direct.q, rtol=1e-12, atol=1e-12)
    assert np.abs(np.asarray(rollouts.u)).max(axis=(0, 1))[0] <= 1.0


@pytest.mark.parametrize(
    "spec, match",
    [
        (ScenarioSpec(mismatch={"d": 0.1}), r"mismatch parameter 'd' is not one of \['L', 'r'\]"),
        (ScenarioSpec(mismatch={"L": 1.5}), r"mismatch\['L'\] must be in \[0, 1\)"),
        (ScenarioSpec(q0_box=(0.1, 0.1)), "q0_box must be 3 finite numbers"),
        (ScenarioSpec(slip_std=(-0.1, 0.0)), "slip_std must be 2 finite numbers"),
        (ScenarioSpec(delay=(3, 1)), "delay must be"),
        (ScenarioSpec(reference={"reverse": 1.0}), "reference field 'reverse' is not one of"),
    ],
)
def test_bad_specs_are_refused_naming_the_entry(spec, match):
    with pytest.raises(ValueError, match=match):
        sample(spec, SETUP, seed=0, n=2)
