"""The learned residual controller (diffwmr.controllers.residual) and truncated
back-propagation through time (simulate(truncate=)): a fresh residual is its base law
exactly, its gradients are right, and training through the simulator lowers the cost on
held-out scenarios and resumes bit for bit."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book
from diffwmr.controllers import make, residual
from tuning import run

STEPS = 120  # 4 s of Example 3.9 (dt = 0.033 s)


def _setup(controller, gains):
    s = book.example("3.9")
    return s._replace(controller=controller, gains=gains, steps=STEPS)


def _run(setup, gains, **options):
    return setup.run(gains=gains, q0=jnp.asarray([0.3, -0.2, 0.5]), **options)


def test_a_fresh_residual_is_its_base_law_exactly():
    law = make("residual", base="linear_tracking", hidden=(8, 8), seed=3)
    base = book.example("3.9")
    fresh = law.default_gains
    assert np.any(np.asarray(fresh.weights) != 0)  # random hidden layers, zero output layer
    got = _run(_setup(law, fresh), fresh)
    want = _run(base._replace(steps=STEPS), base.gains)
    np.testing.assert_array_equal(np.asarray(got.q), np.asarray(want.q))
    np.testing.assert_array_equal(np.asarray(got.u), np.asarray(want.u))


def test_the_correction_is_bounded_and_the_layers_unflatten_the_weights():
    hidden, bound = (4, 3), (0.2, 2.0)
    n = residual.n_weights(hidden)
    assert n == (6 * 4 + 4) + (4 * 3 + 3) + (3 * 2 + 2)
    w = 50.0 * jax.random.normal(jax.random.key(0), (n,))
    (W1, b1), (W2, b2), (W3, b3) = residual.layers(w, hidden)
    assert W1.shape == (6, 4) and b3.shape == (2,)
    np.testing.assert_array_equal(np.concatenate([a.ravel() for a in (W1, b1, W2, b2, W3, b3)]), w)
    x = jax.random.normal(jax.random.key(1), (100, 6))
    du = jax.vmap(lambda x: residual.correction(w, hidden, bound, x))(x)
    assert np.all(np.abs(np.asarray(du)) <= np.asarray(bound))


@pytest.mark.parametrize(
    "options, message",
    [
        ({"base": "residual"}, "base must be one of"),
        ({"base": "moving_point"}, "the command of base moving_point must be one of"),
        ({"hidden": ()}, "hidden must"),
        ({"hidden": (0,)}, "hidden width must be"),
        ({"bound": (0.2, -1.0)}, "bound must be"),
        ({"bound": (0.2,)}, "bound must"),
    ],
)
def test_bad_residual_options_are_refused(options, message):
    with pytest.raises((ValueError, TypeError), match=message):
        make("residual", **options)


def _loss(setup, **options):
    def loss(w):
        gains = setup.gains._replace(weights=w)
        out = _run(setup, gains, **options)
        return jnp.sum((out.q[-1, :2] - jnp.asarray([1.0, 0.5])) ** 2) + 1e-3 * jnp.sum(out.u**2)

    return loss


def test_residual_gradients_match_central_differences_and_forward_mode():
    with jax.enable_x64(True):
        law = make("residual", hidden=(4,), seed=1)
        w0 = 0.3 * jax.random.normal(jax.random.key(2), law.default_gains.weights.shape)
        w0 = jnp.asarray(w0, jnp.float64)
        to64 = lambda x: jnp.asarray(x, jnp.float64)
        gains = law.default_gains._replace(
            base=jax.tree_util.tree_map(to64, law.default_gains.base), weights=w0
        )
        loss = _loss(_setup(law, gains))
        direction = jax.random.normal(jax.random.key(3), w0.shape, jnp.float64)
        reverse = jnp.vdot(jax.grad(loss)(w0), direction)
        forward = jax.jvp(loss, (w0,), (direction,))[1]
        h = 1e-6
        central = (loss(w0 + h * direction) - loss(w0 - h * direction)) / (2 * h)
        np.testing.assert_allclose(reverse, forward, rtol=1e-10)
        np.testing.assert_allclose(reverse, central, rtol=1e-6)


def test_truncation_keeps_the_values_and_cuts_the_gradient():
    with jax.enable_x64(True):
        base = book.example("3.9")._replace(steps=STEPS)
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), base.gains)

        def loss(zeta, **options):
            out = _run(base, gains._replace(zeta=zeta), **options)
            return jnp.sum(out.q[-1] ** 2)

        zeta = jnp.float64(0.9)
        assert loss(zeta, truncate=10) == loss(zeta)  # the same value, bit for bit
        full = jax.grad(loss)(zeta)
        assert jax.grad(lambda z: loss(z, truncate=STEPS))(zeta) == full  # one window: all
        # a window of 1 step: only the last step's direct dependence on the gains remains
        one = jax.grad(lambda z: loss(z, truncate=1))(zeta)
        ten = jax.grad(lambda z: loss(z, truncate=10))(zeta)
        assert one != full and ten != full
        assert abs(one) < abs(full)


TINY = {
    "controller": "residual",
    "controller_options": {"hidden": [8, 8]},
    "example": "3.9",
    # 32 of each, lr 0.005: with 16 and 0.002 the held-out cost's fall was within the draw's
    # luck (the exact plant and the new noise stream each flipped it)
    "scenarios": {"n_train": 32, "n_validation": 32},
    "goals": {"success": "none", "soft": ["cost"]},
    "objective": {"aggregate": "mean"},
    "validation": {"n_scenarios": 0},
    "tuner": {
        "method": "adam",  # the gradient phase, by its optimiser's name
        "checkpoint_every": 2,
        "gradient": {"steps": 6, "chunk": 2, "learning_rate": 0.005, "window": 100, "patience": 0},
    },
}


def test_adam_is_the_gradient_phase_by_its_optimisers_name():
    from tuning import problem

    settings = {
        m: problem.prepare(run.resolve(TINY | {"tuner": TINY["tuner"] | {"method": m}})).run
        for m in ("adam", "gradient")
    }
    assert settings["adam"].phases == settings["gradient"].phases == ("gradient",)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("residual")
    config = run.resolve(TINY)
    return config, out, run.tune(config, out / "whole", progress=False, figures=False)


def test_training_through_the_simulator_lowers_the_held_out_cost(trained):
    _, _, result = trained
    book_cost = result["validation"]["book"]["mean"]
    tuned_cost = result["validation"]["tuned"]["mean"]
    assert result["selected"] == "tuned", result["selection"]
    assert tuned_cost < book_cost
    assert len(result["all_gains"]["weights"]) == residual.n_weights((8, 8))


def test_a_result_keeps_the_nested_base_gains_and_reads_back_as_the_tuned_law(trained):
    """``all_gains`` of a residual law: ``base`` a table of the book law's gains (it was
    written as one array, unreadable as the law's gains), read back whole by the studies
    (validation.gains_from) and exported as ``base.zeta``."""
    from diffwmr.validation import gains_from
    from tuning import export

    _, out, result = trained
    on_disk = json.loads((out / "whole" / "result.json").read_text())["all_gains"]
    assert set(on_disk["base"]) == {"zeta", "g"}
    default = run.prepare(run.resolve(TINY)).setup.gains
    back = gains_from(on_disk, default)
    np.testing.assert_array_equal(back.weights, np.asarray(result["all_gains"]["weights"]))
    assert float(back.base.zeta) == float(default.base.zeta)  # the base law is not tuned
    gains, _ = export.read_gains(out / "whole" / "result.json")
    assert set(export.parameters(gains)) == {"base.zeta", "base.g", "weights"}


@pytest.mark.slow  # (resume of a gradient phase: test_tuning_run's twin in the default suite)
def test_a_resumed_training_equals_an_uninterrupted_one(trained):
    config, out, whole = trained

    def stop(phase, done):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run.tune(config, out / "cut", progress=False, figures=False, callback=stop)
    resumed = run.tune(config, out / "cut", resume=True, progress=False, figures=False)
    np.testing.assert_array_equal(resumed["all_gains"]["weights"], whole["all_gains"]["weights"])
    assert [r["loss"] for r in resumed["history"]] == [r["loss"] for r in whole["history"]]


def test_the_printed_table_summarises_the_weights(trained):
    from tuning.report import format_table

    text = format_table(trained[2])
    assert max(len(line) for line in text.splitlines()) < 200
    assert f"{residual.n_weights((8, 8))} entries" in text
