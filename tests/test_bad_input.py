"""Bad input gets a clear error before anything is traced (issue 9).

Every registered law is covered through ``tests/laws.py``: bad configuration is refused by the
factory, bad gains by ``Controller.check`` / :func:`diffwmr.simulate` — each error names the
argument or gain and what is allowed, and is raised before the law's functions run.
"""

import inspect
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book
from diffwmr.controllers import REGISTRY, make
from tests.laws import FIRST, SCENES, TS, missing_scenes


def test_every_registered_law_has_a_scene():
    assert not missing_scenes(), f"add a Scene to tests/laws.py for {missing_scenes()}"


def _untraceable(ctrl):
    """The controller with init/step that fail loudly: an error must come before them."""

    def never(*args):
        raise AssertionError("the law was traced before its input was checked")

    return ctrl._replace(init=never, step=never)


def _simulate(scene, gains, ctrl=None):
    ctrl = _untraceable(ctrl or scene.controller())
    return dw.simulate(scene.model, ctrl, gains, scene.q0, scene.reference, dt=TS, steps=3)


def _fields(gains, prefix=""):
    """``(path, value)`` of every gain field, nested NamedTuples (the camera) flattened."""
    out = []
    for name in getattr(gains, "_fields", ()):
        value = getattr(gains, name)
        if hasattr(value, "_fields"):
            out += _fields(value, f"{prefix}{name}.")
        else:
            out.append((f"{prefix}{name}", value))
    return out


def _replace(gains, path, value):
    head, _, rest = path.partition(".")
    if rest:
        return gains._replace(**{head: _replace(getattr(gains, head), rest, value)})
    return gains._replace(**{head: value})


GAIN_FIELDS = [
    pytest.param(s, path, id=f"{s.name}-{path}")
    for s in FIRST.values()
    for path, _ in _fields(s.controller().default_gains)
]


@pytest.mark.parametrize("scene", SCENES, ids=lambda s: s.label)
def test_default_gains_pass_the_check(scene):
    ctrl = scene.controller()
    if ctrl.check is not None:
        ctrl.check(ctrl.default_gains)


@pytest.mark.parametrize("scene, path", GAIN_FIELDS)
def test_a_nan_gain_is_refused_by_simulate_naming_it(scene, path):
    gains = scene.controller().default_gains
    value = dict(_fields(gains))[path]
    bad = _replace(gains, path, jnp.full(np.shape(value), jnp.nan))
    with pytest.raises(ValueError, match=path.split(".")[-1]):
        _simulate(scene, bad)


@pytest.mark.parametrize("scene, path", GAIN_FIELDS)
def test_a_gain_of_the_wrong_shape_or_type_is_refused(scene, path):
    gains = scene.controller().default_gains
    shape = np.shape(dict(_fields(gains))[path])
    with pytest.raises(ValueError, match=rf"{path.split('.')[-1]} must have shape"):
        _simulate(scene, _replace(gains, path, jnp.ones((7, *shape))))
    with pytest.raises(TypeError, match=rf"{path.split('.')[-1]} must be a number"):
        _simulate(scene, _replace(gains, path, "1.0"))


@pytest.mark.parametrize(
    "scene",
    [s for s in FIRST.values() if _fields(s.controller().default_gains)],
    ids=lambda s: s.name,
)
def test_gains_of_another_law_are_refused(scene):
    class Other(NamedTuple):
        unrelated: float = 1.0

    with pytest.raises(TypeError, match="default_gains"):
        _simulate(scene, Other())


# --- each law's own range checks -------------------------------------------------------------

# (law, config, gain path, bad value, message) — checked by Controller.check and by simulate.
RANGE_CHECKS = [
    ("orientation", {}, "K", 0.0, "K must be > 0"),
    ("orientation", {}, "K", -2.0, "K must be > 0"),
    ("orientation_pi", {"dt": TS}, "K2", -1.0, "K2 must be > 0"),
    ("forward_motion", {}, "K", -1.0, "K must be > 0"),
    ("linear_tracking", {}, "zeta", -0.9, "zeta must be > 0"),
    ("nonlinear_tracking", {}, "g", 0.0, "g must be > 0"),
    ("periodic_tracking", {"schedule": "constant"}, "Ky", -30.0, "Ky must be > 0"),
    ("four_state_tracking", {}, "a", 2.0, "a must be > 2"),
    ("four_state_tracking", {}, "a", 1.0, "a must be > 2"),
    ("four_state_tracking", {}, "n", 1.5, "n must be a positive integer"),
    ("four_state_tracking", {}, "n", 0.0, "n must be a positive integer"),
    ("four_state_tracking", {"schedule": "constant"}, "n", 2.5, "n must be a positive integer"),
    ("four_state_tracking", {"schedule": "constant"}, "Kx", -3.0, "Kx must be > 0"),
    ("moving_point", {}, "K_v", -5.0, "K_v must be > 0"),
    ("feedback_linearization", {"dt": TS}, "k2", 0.0, "k2 must be > 0"),
    ("fuzzy_tracking", {}, "omega_bounds", np.array([1.0, -1.0]), "omega_bounds must be"),
    ("mpc_tracking", {"dt": TS}, "a_r", 1.0, r"a_r must be in \[0, 1\)"),
    ("mpc_tracking", {"dt": TS}, "R", np.array([0.0, 1e-3]), "R must be 2 weights > 0"),
    ("mpc_tracking", {"dt": TS}, "Q", np.array([-1.0, 40.0, 0.1]), "Q must be 3 weights >= 0"),
    ("pso_tracking", {"dt": TS}, "Q", np.array([-4.0, 80.0, 0.1]), "Q must be 3 weights >= 0"),
    ("line_segments", {}, "V0", 0.0, "V0 must be > 0"),
    ("line_segments", {}, "Ki", -1.0, "Ki must be >= 0"),
    ("reference_position", {}, "K1", -5.0, "K1 must be > 0"),
    ("reference_position", {}, "D_stop", -0.1, "D_stop must be >= 0"),
    ("intermediate_point", {}, "d_tol", 0.0, "d_tol must be > 0"),
    ("intermediate_direction", {}, "r", -0.2, "r must be > 0"),
    ("line_circle", {"dt": TS}, "curve_zone", 0.5, "curve_zone must be > 2 R"),
    ("line_circle", {"dt": TS}, "a_max", 0.0, "a_max must be > 0"),
    ("visual_servoing", {}, "k_omega", 0.0, "k_omega must be > 0"),
    ("visual_servoing", {}, "camera.alpha_f", -300.0, "alpha_f must be > 0"),
    ("residual", {"hidden": (8,)}, "base.zeta", -0.9, "zeta must be > 0"),
]


@pytest.mark.parametrize(
    "name, config, path, value, message",
    RANGE_CHECKS,
    ids=[f"{r[0]}-{r[2]}={r[3]}" for r in RANGE_CHECKS],
)
def test_out_of_range_gains_are_refused(name, config, path, value, message):
    scene = next(s for s in SCENES if s.name == name)
    ctrl = make(name, **config)
    bad = _replace(ctrl.default_gains, path, value)
    with pytest.raises(ValueError, match=message):
        ctrl.check(bad)
    with pytest.raises(ValueError, match=message):
        _simulate(scene, bad, ctrl)
    # Under jit the gains are tracers: the check stands aside instead of failing on them.
    ctrl.check(jax.tree_util.tree_map(jnp.asarray, ctrl.default_gains))
    jax.jit(lambda g: ctrl.check(g) or 0.0)(ctrl.default_gains)


def test_every_law_with_gains_has_range_checks_listed():
    checked = {r[0] for r in RANGE_CHECKS}
    ranged = {name for name, s in FIRST.items() if make(name, **s.config).check is not None}
    assert ranged <= checked, f"list range checks of {sorted(ranged - checked)}"


# --- configuration: every factory argument, found from its signature --------------------------


def _required(scene):
    return {"dt": TS} if "dt" in scene.config else {}


def _bad_values(name, param):
    """``(value, exception)`` pairs a factory argument must refuse, by the kind of its default."""
    default = param.default
    if param.default is inspect.Parameter.empty or default is None:  # dt, temperature
        return [(math.nan, ValueError), (-1.0, ValueError), (0.0, ValueError), ("1", TypeError)]
    if isinstance(default, bool):
        return [("yes", TypeError), (None, TypeError)]
    if isinstance(default, str):
        return [("bogus", ValueError), (None, ValueError)]
    if isinstance(default, int):
        return [(0, ValueError), (1.5, (TypeError, ValueError)), ("2", (TypeError, ValueError))]
    if isinstance(default, float):
        return [(math.nan, ValueError), (-1.0, ValueError), ("1", TypeError)]
    return []


# Arguments that take any value of their type (a PRNG seed) or sequences (checked by shape).
FREE = {
    ("pso_tracking", "seed"),
    ("pso_tracking", "spread"),
    ("pso_tracking", "step_max"),
    ("residual", "seed"),
}
# (law, argument, bad value) not yet refused by their module (owned elsewhere; reported).

CONFIG_CASES = [
    pytest.param(scene, pname, value, exc, id=f"{scene.name}-{pname}={value!r}")
    for scene in FIRST.values()
    for pname, param in inspect.signature(REGISTRY[scene.name]).parameters.items()
    if (scene.name, pname) not in FREE
    for value, exc in _bad_values(scene.name, param)
]


@pytest.mark.parametrize("scene, pname, value, exc", CONFIG_CASES)
def test_bad_configuration_is_refused_by_the_factory_naming_it(scene, pname, value, exc):
    config = {**_required(scene), pname: value}
    if scene.name == "line_segments" and pname == "dt":
        config["pid"] = True
    with pytest.raises(exc, match=pname):
        make(scene.name, **config)


@pytest.mark.parametrize(
    "name, config, message",
    [
        ("linear_tracking", {"schedule": "Scheduled"}, "schedule must be one of"),
        ("orientation", {"drive": "car"}, "drive must be one of"),
        ("orientation", {"drive": ["diff"]}, "drive must be one of"),
        ("mpc_tracking", {"dt": TS, "horizon": 4.0}, r"horizon must be an integer in \[1, 100\]"),
        ("feedback_linearization", {"dt": math.inf}, "dt must be a finite number > 0"),
        ("reference_position", {"v_max": -1.0}, r"v_max must be a number > 0 \(inf"),
        ("intermediate_point", {"temperature": math.inf}, "temperature must be None"),
        ("line_segments", {"pid": True}, "pid=True needs the sampling time dt"),
        ("nope", {}, "controller must be one of"),
    ],
)
def test_bad_options_name_what_is_allowed(name, config, message):
    with pytest.raises((ValueError, TypeError), match=message):
        make(name, **config)


def test_numpy_integers_and_floats_are_accepted_as_configuration():
    ctrl = make("mpc_tracking", dt=np.float64(TS), horizon=np.int64(3))
    assert ctrl.dt == TS
    make("reference_position", upgraded=np.bool_(True), v_max=math.inf)


def test_a_waypoint_list_that_is_not_a_polyline_is_refused():
    scene = FIRST["line_segments"]
    with pytest.raises(ValueError, match=r"\(n, 2\) waypoints with n >= 2"):
        dw.simulate(
            scene.model,
            scene.controller(),
            scene.controller().default_gains,
            scene.q0,
            dw.references.Waypoints(jnp.zeros((1, 2))),
            dt=TS,
            steps=3,
        )


def test_simulate_refuses_a_reference_or_model_of_the_wrong_kind():
    scene = FIRST["reference_position"]
    ctrl = _untraceable(scene.controller())
    with pytest.raises(TypeError, match="reference must have a sample"):
        dw.simulate(scene.model, ctrl, ctrl.default_gains, scene.q0, (2.0, 1.0), dt=TS, steps=3)
    with pytest.raises(TypeError, match="model must be a diffwmr model"):
        dw.simulate("diff", ctrl, ctrl.default_gains, scene.q0, scene.reference, dt=TS, steps=3)


# --- book.example -----------------------------------------------------------------------------


def test_book_example_refuses_unknown_and_ambiguous_numbers():
    with pytest.raises(ValueError, match=r"example must be one of \['3.1'"):
        book.example("9.9")
    with pytest.raises(ValueError, match="example must be one of"):
        book.example(None)
    with pytest.raises(TypeError, match="ambiguous"):
        book.example(3.1)  # 3.1 or 3.10?
    assert book.example(3.9).name == "3.9"
    assert book.example("3.10").name == "3.10"


@pytest.mark.parametrize("num", sorted(book.EXAMPLES))
def test_book_example_gains_pass_their_law_check_and_nan_is_refused(num):
    setup = book.example(num)
    if not isinstance(setup, book.Setup):
        return
    if setup.controller.check is not None:
        setup.controller.check(setup.gains)
    fields = _fields(setup.gains)
    if not fields:
        return
    path, value = fields[0]
    bad = _replace(setup.gains, path, jnp.full(np.shape(value), jnp.nan))
    with pytest.raises(ValueError, match=path.split(".")[-1]):
        setup.run(gains=bad)
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        setup._replace(steps=0).run()
    with pytest.raises(ValueError, match="q0 must be finite"):
        setup.run(q0=(math.nan, 0.0, 0.0))


# --- make(name) of a law that needs dt (issue 30, deliver 5) ---------------------------------


@pytest.mark.parametrize(
    "name, num",
    [
        ("feedback_linearization", "3.8"),
        ("mpc_tracking", "3.13"),
        ("pso_tracking", "3.14"),
        ("line_circle", "3.5"),
    ],
)
def test_make_without_dt_refuses_naming_the_book_set_up_that_has_one(name, num):
    """The sampling time is the set-up's: the laws never import the set-ups (issue 44)."""
    with pytest.raises(TypeError, match=rf"{name} needs dt=.*book\.example\('{num}'\)"):
        make(name)
    assert make(name, dt=0.01).dt == 0.01
    assert book.example(num).controller.dt == book.example(num).dt  # the set-up builds its own


def test_make_without_dt_of_a_law_with_no_book_set_up_says_what_is_missing():
    with pytest.raises(TypeError, match=r"orientation_pi needs dt=.*no book set-up gives one"):
        make("orientation_pi")


def test_the_generic_checks_name_the_argument_and_the_range():
    from diffwmr import validation as v

    inf = math.inf
    assert v.check_range("a", inf, 2.0, open_low=True) == inf  # an included infinite end
    for value, bounds, message in [
        (np.nan, (2.0,), "a must be a finite number > 2, got nan"),  # NaN never passes
        (inf, (0.0, inf), "a must be a finite number >= 0, got inf"),
        (1.0, (0.0, 1.0), "a must be in [0, 1), got 1.0"),
        (np.array([0.5, 2.0]), (0.0, 1.0), "a must be in [0, 1), got array([0.5, 2. ])"),
    ]:
        with pytest.raises(ValueError) as err:
            v.check_range("a", value, *bounds, open_low=bounds == (2.0,), open_high=True)
        assert str(err.value) == message
    with pytest.raises(TypeError, match="a must be > 2, got 'x'"):
        v.check_range("a", "x", 2.0, open_low=True)
    assert jax.jit(lambda x: v.check_range("a", x, 2.0) * 0)(1.0) == 0  # a tracer passes
    with pytest.raises(ValueError, match=r"R must be 2 weights > 0, got \[1.0, 0.0\]"):
        v.check_vector("R", [1.0, 0.0], 2, positive=True)
    v.check_vector("Q", np.ones((5, 3)), 3)  # a batch of weights
    with pytest.raises(ValueError, match=r"q0 must be 3 finite numbers >= 0"):
        v.check_vector("q0", np.ones((5, 3)), 3, noun="finite numbers", batched=False)
    v.check_shape("K", jnp.zeros((7, 4, 2, 3)), (..., 4, 2, 3))
    with pytest.raises(
        ValueError, match=r"K must have shape \(\.\.\., 4, 2, 3\), got shape \(4, 2\)"
    ):
        v.check_shape("K", np.zeros((4, 2)), (..., 4, 2, 3))
    with pytest.raises(ValueError, match=r"p must be \(n, 2\) points, got shape \(1, 2\)"):
        v.check_shape("p", np.zeros((1, 2)), (range(2, 99), 2), "be (n, 2) points")
    with pytest.raises(ValueError, match=r"mode 'x' is not one of \['a', 'b'\]"):
        v.check_known("mode", "x", ("a", "b"))
    with pytest.raises(ValueError, match=r"fields must be among \('a',\), got \['b'\]"):
        v.check_subset("fields", ["a", "b"], ("a",))
    with pytest.raises(ValueError, match="^pid=True needs dt$"):
        v.check_needs("pid=True", "dt", False)


def test_an_accumulator_without_its_methods_or_a_hash_is_refused():
    setup = book.example("3.9")._replace(steps=3)

    class Unhashable(NamedTuple):
        fields: list

        def init(self, *a):
            return 0

        update = result = init

    for bad, said in ((object(), "init, update and result"), (Unhashable([1]), "hashable")):
        with pytest.raises(TypeError, match=f"accumulate must .*{said}"):
            setup.run(accumulate=bad)
