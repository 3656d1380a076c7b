"""Impossible plants are refused (issue 31, item 9): every model parameter has a declared
physical range (:data:`diffwmr.validation.PARAMETER_RANGES`), checked where it is concrete —
in ``model.json`` and in :func:`diffwmr.simulate` — and a rollout that leaves the float range
says so instead of returning NaN silently."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import identified, validation
from diffwmr.controllers import make
from diffwmr.models import WheelMismatch
from diffwmr.references import Pose

DIFF = {
    "model": "diff_drive",
    "params": {"r_right": 0.0306, "r_left": 0.0297, "L": 0.21, "tau": 0.1, "delay": 1},
    "std": {"r_right": 1e-5, "r_left": 1e-5, "L": 1e-4, "tau": 1e-3, "delay": None},
    "nominal": {"L": 0.2, "r": 0.03},
}
CAR = {
    "model": "ackermann",
    "params": {"d": 0.3, "speed_scale": 0.97, "steer_gain": 1.1, "steer_offset": 0.01},
    "std": {},
    "nominal": {"d": 0.3, "alpha_max": 0.8},
}


def _changed(base, entry, key, value):
    data = json.loads(json.dumps(base))
    data[entry][key] = value
    return data


@pytest.mark.parametrize(
    "base, entry, key, value, message",
    [
        (DIFF, "nominal", "r_left", 0.0, r"nominal\['r_left'\] must be > 0 and <= 10 \(m\)"),
        (DIFF, "nominal", "L", 1e9, r"nominal\['L'\] must be > 0 and <= 100 \(m\)"),
        (DIFF, "params", "r_right", -0.03, r"params\['r_right'\] must be > 0 and <= 10 \(m\)"),
        (DIFF, "params", "tau", 1e5, r"params\['tau'\] must be >= 0 and <= 10 \(s\)"),
        (DIFF, "params", "delay", 10**12, r"params\['delay'\] must be an integer in \[0, 1000\]"),
        (CAR, "params", "speed_scale", 0.0, r"params\['speed_scale'\] must be > 0 and <= 10"),
        (CAR, "params", "speed_scale", -1.0, r"params\['speed_scale'\] must be > 0 and <= 10"),
        (CAR, "params", "steer_gain", 0.0, r"params\['steer_gain'\] must be > 0 and <= 10"),
        (CAR, "params", "steer_offset", 2.0, r"params\['steer_offset'\] must be > -1.5708"),
        (CAR, "nominal", "alpha_max", 10.0, r"nominal\['alpha_max'\] must be > 0 and <= 1.5708"),
        (CAR, "nominal", "speed_scale", -2.0, r"nominal\['speed_scale'\] must be > 0"),
    ],
)
def test_model_json_refuses_an_impossible_plant_naming_key_and_range(
    tmp_path, base, entry, key, value, message
):
    identified.from_dict(base)  # the unchanged model is accepted
    path = tmp_path / "model.json"
    path.write_text(json.dumps(_changed(base, entry, key, value)))
    with pytest.raises(ValueError, match=message) as err:
        identified.load_model(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_every_model_parameter_has_a_declared_range():
    fields = set(dw.DiffDrive._fields) | set(dw.Ackermann._fields)
    fields |= {p for names in identified.PARAMETERS.values() for p in names}
    assert fields <= set(validation.PARAMETER_RANGES), fields - set(validation.PARAMETER_RANGES)
    for name, allowed in validation.PARAMETER_RANGES.items():
        assert allowed.low < allowed.high and allowed.unit is not None, name


# --- simulate --------------------------------------------------------------------------------

CONSTANT = make("constant")
GAINS = CONSTANT.default_gains._replace(v=0.3, omega=0.5)


def _run(model, q0=(0.0, 0.0, 0.0), **options):
    return dw.simulate(model, CONSTANT, GAINS, q0, Pose(), dt=0.05, steps=4, **options)


@pytest.mark.parametrize(
    "model, options, message",
    [
        (dw.Ackermann(d=0.0), {}, r"model\.d must be > 0 and <= 100 \(m\), got 0\.0"),
        (dw.Ackermann(d=-0.1), {}, r"model\.d must be > 0"),
        (dw.Ackermann(alpha_max=-0.1), {}, r"model\.alpha_max must be > 0 and <= 1\.5708"),
        (dw.Ackermann(alpha_max=10.0), {}, r"model\.alpha_max must be > 0 and <= 1\.5708"),
        (dw.Ackermann(speed_scale=0.0), {}, r"model\.speed_scale must be > 0"),
        (
            WheelMismatch(dw.DiffDrive(), dw.DiffDrive(L=0.0)),
            {},
            r"model\.plant\.L must be > 0 and <= 100 \(m\), got 0\.0",
        ),
        (
            WheelMismatch(dw.DiffDrive(r_left=-0.03), dw.DiffDrive()),
            {},
            r"model\.nominal\.r_left must be > 0",
        ),
        (dw.DiffDrive(r=jnp.array([0.03, 0.0])), {}, r"model\.r must be > 0"),
        (dw.Ackermann(), {"controller_model": dw.Ackermann(d=0.0)}, r"controller_model\.d"),
        (dw.DiffDrive(), {"controller_model": dw.DiffDrive(L=-0.2)}, r"controller_model\.L"),
    ],
)
def test_simulate_refuses_an_impossible_concrete_plant(model, options, message):
    with pytest.raises(ValueError, match=message):
        _run(model, **options)


def test_traced_plant_parameters_pass_unchecked():
    """Under jit and grad the value is unknown: the check steps aside (never a tracer error)."""
    final = jax.jit(lambda d: _run(dw.Ackermann(d=d)).q[-1, 2])
    assert np.isclose(final(0.2), 4 * 0.05 * 0.5, rtol=1e-9)  # the car's yaw rate is ω
    heading = lambda L: _run(WheelMismatch(dw.DiffDrive(), dw.DiffDrive(L=L))).q[-1, 2]
    # φ(T) = ω T L_n / L_p: dφ/dL_p = −ω T L_n / L_p²
    assert np.isclose(jax.grad(heading)(0.25), -0.5 * 0.2 * 0.2 / 0.25**2, rtol=1e-9)


@pytest.mark.parametrize("q0", [(1e30, 0.0, 0.0), (0.0, -2e6, 0.0), (0.0, 0.0, 1e30)])
def test_a_start_beyond_the_pose_bound_is_refused(q0):
    with pytest.raises(ValueError, match=r"q0 must lie within ±1e\+06 \(m, m, rad\)"):
        _run(dw.DiffDrive(), q0=q0)
    _run(dw.DiffDrive(), q0=(1e5, -1e5, 100.0))  # far, but a place


def test_a_rollout_that_leaves_the_float_range_says_so():
    setup = dw.book.example("3.9")
    huge = jax.tree_util.tree_map(lambda g: jnp.full(np.shape(g), 1e30), setup.gains)
    with pytest.warns(RuntimeWarning, match=r"1 of 1 rollouts became non-finite at step \d+"):
        run = setup.run(gains=huge)
    assert not np.all(np.isfinite(run.q))
    batch = jnp.stack([jnp.asarray(setup.q0), jnp.asarray(setup.q0)])
    with pytest.warns(RuntimeWarning, match=r"2 of 2 rollouts became non-finite"):
        setup.run(gains=huge, q0=batch)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        setup.run(gains=huge, accumulate=dw.metrics.Running(fields=("ise_position",)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.all(np.isfinite(setup.run().q))  # a finite run is silent
        never = dw.metrics.RunningMetrics(dw.metrics.Criteria(tolerance=1e-9))
        assert np.isinf(setup.run(accumulate=never).value.settling_time)  # inf by design
        jax.jit(lambda g: setup.run(gains=g).q)(huge)  # traced: nothing to say
