"""The one configuration layer of ``diffwmr montecarlo`` and ``diffwmr tune``: a declared
schema engine, the TOML reader, and the tables both commands share.

A schema is a dict of :class:`Leaf` declarations (and nested dicts for sub-tables).
:func:`resolve` checks a raw dict (parsed TOML, or ``config.json`` of a run) against it and
fills in the defaults: an unknown key, a value of the wrong kind or out of its range is a
one-line ``ValueError`` naming the key path (``scenarios.delay``) and what it allows. The
commands then turn the resolved dict into typed settings once (``prepare``), and nothing
downstream reads the raw dict.

Shared tables: ``[scenarios]`` (the distribution of :class:`~diffwmr.scenarios.ScenarioSpec`,
with its ``[scenarios.actuator]``) and ``[criteria]`` (:class:`~diffwmr.metrics.Criteria`).
:data:`STANDARD_SCENARIOS` and :data:`STANDARD_CRITERIA` are the conditions that ``tune``
trains on and ``montecarlo`` tests by default — one robot, one set of conditions.
"""

from __future__ import annotations

import copy
import inspect
import math

from diffwmr.scenario_fields import ACTUATOR_SCHEMA as ACTUATOR  # noqa: F401 - re-exported
from diffwmr.scenarios import ScenarioSpec
from diffwmr.schema import (  # noqa: F401 - the engine, re-exported: one config layer
    SEED_LIMIT,
    Leaf,
    OptionalTable,
    check_leaf,
    integer,
    is_number,
    load_toml,
    number,
    number_or_text,
    optional,
    resolve,
    show_key,
    table,
    text,
    texts,
    vector,
)
from diffwmr.validation import echo


def check_options(name, options, where):
    """Raise ValueError unless every key of ``options`` is an argument of controller
    ``name``'s factory (naming the unknown key ``where.key`` and the accepted ones)."""
    from diffwmr.controllers import REGISTRY

    if name not in REGISTRY:
        raise ValueError(f"controller must be one of {sorted(REGISTRY)}, got {echo(name)}")
    accepted = inspect.signature(REGISTRY[name]).parameters
    unknown = sorted(set(options) - set(accepted), key=str)
    if unknown:
        raise ValueError(
            f"unknown config key {where}.{show_key(unknown[0])}; "
            f"{name} accepts: {', '.join(accepted) or 'nothing'}"
        )


def build_controller(name, options, setup, where):
    """The controller ``name`` built with the factory ``options`` (checked) for ``setup``:
    a law that needs the sampling time gets the set-up's ``dt`` unless the options give it,
    and must then give the same. Returns the set-up with that controller and its book gains.
    """
    from diffwmr.controllers import REGISTRY, make

    options = dict(options)
    check_options(name, options, where)
    if "dt" in inspect.signature(REGISTRY[name]).parameters and "dt" not in options:
        options["dt"] = setup.dt
    try:
        controller = make(name, **options)
    except (ValueError, TypeError) as err:  # the factory's own check, named as a config key
        kind = TypeError if isinstance(err, TypeError) else ValueError
        raise kind(f"config key {where} of {name}: {err}") from None
    if controller.dt is not None and not math.isclose(controller.dt, setup.dt):
        raise ValueError(
            f"config key {where}.dt must be the sampling time {setup.dt} s of example "
            f"{setup.name}, got {controller.dt}"
        )
    if controller.command == "ackermann" and setup.model.command != "ackermann":
        raise ValueError(
            f"config key {where}: {name} with these options commands a steering angle, but "
            f"the set-up {setup.name} drives a {type(setup.model).__name__}"
        )
    if controller == setup.controller:
        return setup
    return setup._replace(controller=controller, gains=controller.default_gains)


# --- the shared tables ----------------------------------------------------------------------

STANDARD_CRITERIA = {"tolerance": 0.02, "settle_time": 5.0, "heading_tolerance": 0.5, "bound": 2.0}
"""Success: within 2 cm and 0.5 rad of the reference from 5 s on (so tracking the path in
reverse fails); diverged: ever 2 m further off than at the start (or non-finite)."""

CRITERIA = {
    "tolerance": number(STANDARD_CRITERIA["tolerance"], 0, strict=True, unit="m"),
    "settle_time": number(STANDARD_CRITERIA["settle_time"], 0, unit="s"),
    "heading_tolerance": number(
        STANDARD_CRITERIA["heading_tolerance"],
        0,
        strict=True,
        unit="rad; inf: the heading is not judged",
        infinite_ok=True,
    ),
    "bound": number(STANDARD_CRITERIA["bound"], 0, strict=True, unit="m"),
}


def scenario_schema(spec_type=None):
    """The ``[scenarios]`` schema of :class:`~diffwmr.scenarios.ScenarioSpec` (or of another
    ``spec_type`` of :func:`~diffwmr.scenario_fields.spec_type`): each field's declared entry
    (:mod:`diffwmr.scenario_fields`)."""
    return {f.name: f.schema for f in (spec_type or ScenarioSpec)._declared}


def _defaults(schema):
    """The values a schema gives when the config does not (sub-tables nested)."""
    out = {}
    for key, entry in schema.items():
        value = _defaults(entry) if isinstance(entry, dict) else copy.deepcopy(entry.default)
        if value not in (None, {}):
            out[key] = value
    return out


SCENARIOS = scenario_schema()
"""The ``[scenarios]`` schema: each field's declared entry (:mod:`diffwmr.scenario_fields`)."""

STANDARD_SCENARIOS = _defaults(SCENARIOS)
"""The conditions ``diffwmr tune`` trains on and ``diffwmr montecarlo`` tests when a
``[scenarios]`` key is not given: starts ±0.3 m, ±2 rad off the reference, 1 cm / 0.02 rad
measurement noise, 5 % wheel slip, an actuator delay of 0–6 steps, the saturation
|v| ≤ 0.6 m/s, |ω| ≤ 6 rad/s, and the model's standard mismatch (:data:`STANDARD_MISMATCH`)."""


def scenario_spec(table_, setup, spec_type=None):
    """The :class:`~diffwmr.scenarios.ScenarioSpec` (or ``spec_type``) of a resolved
    ``[scenarios]`` table for ``setup``: each field's declared reading (the model's
    ``STANDARD_MISMATCH`` when the table gives no mismatch; the actuator fields the table
    does not give are the set-up's, its delay too, which a ``delay`` range replaces)."""
    spec_type = spec_type or ScenarioSpec
    fields = {}
    for field in spec_type._declared:
        value = field.from_config(table_.get(field.name), setup)
        if value is not None:
            fields[field.name] = value
    return spec_type(**fields)


def criteria(table_):
    """The :class:`~diffwmr.metrics.Criteria` of a resolved ``[criteria]`` table."""
    from diffwmr.metrics import Criteria

    # a null heading tolerance (inf in TOML) is "not judged"; the others default when absent
    given = {k: v for k, v in table_.items() if v is not None or k == "heading_tolerance"}
    return Criteria(**given)


def scenarios_file(path):
    """The ``[scenarios]`` and ``[criteria]`` tables of a scenarios file (``--scenarios``),
    resolved; a file may hold either or both, and nothing else."""
    raw = load_toml(path)
    unknown = sorted(set(raw) - {"scenarios", "criteria"}, key=str)
    if unknown:
        raise ValueError(
            f"{path}: unknown table [{show_key(unknown[0])}]; a scenarios file holds "
            "[scenarios] and [criteria]"
        )
    out = {}
    if "scenarios" in raw:
        out["scenarios"] = resolve(raw["scenarios"], scenario_schema(), "scenarios.")
    if "criteria" in raw:
        out["criteria"] = resolve(raw["criteria"], CRITERIA, "criteria.")
    return out


# --- the user's set-up: [setup] ---------------------------------------------------------------


DEFAULT_INTEGRATOR = "exact"
"""``tune`` and ``montecarlo`` simulate the continuous-time plant (:mod:`diffwmr.plant`):
they are not book examples, which keep Euler."""


SETUP = {
    "dt": number(None, 0, strict=True, unit="s, the control period; default: the example's"),
    "duration": number(
        None, 0, strict=True, unit="s; default: the reference file's span, else the example's"
    ),
    "q0": vector(3, unit="m, m, rad; default: the reference's first pose"),
    "reference": text(),  # a CSV trajectory (t,x,y) or waypoints (x,y), or a ROS bag
    "path_topic": text(),  # the bag's nav_msgs/Path topic
    "smoothing": number(0.0, 0, unit="λ of a smoothing spline; 0: through every row"),
    "integrator": text(None, ("exact", "rk4", "euler")),
    "feasibility": text("refuse", ("refuse", "warn")),
    "model": text(),  # the identified model's file (model.json), recorded
    "profile": {  # timing waypoints: the optimal velocity profile (book 3.4)
        "v_max": number(None, 0, strict=True, unit="m/s"),
        "a_max": number(None, 0, strict=True, unit="m/s², radial and tangential"),
        "omega_max": number(None, 0, strict=True, unit="rad/s, the yaw rate; absent: none"),
    },
}
"""The ``[setup]`` table of ``tune`` and ``montecarlo``: the user's control period,
duration, start, reference and integrator (``null``: the example's; the integrator
defaults to ``"exact"``)."""


def build_setup(
    example,
    table,
    model=None,
    controller=None,
    options=None,
    wheel_speed_max=None,
    where="setup",
    options_where="controller_options",
    example_where="example",
):
    """The one place a command's set-up is built: the book's ``example`` with the resolved
    ``[setup]`` ``table`` (its ``dt``, reference, ``duration`` → ``steps = round(duration /
    dt)``, ``q0``, integrator), the identified ``model`` (an
    :class:`~diffwmr.identified.Identified`) as the nominal plant, and the law
    ``controller`` built with its factory ``options`` (a law that needs ``Ts`` gets ``dt``);
    ``wheel_speed_max`` (rad/s) bounds the rim speed that times waypoints.

    Returns ``(setup, record)``: the :class:`~diffwmr.Setup` and what it is, as
    ``result.json`` and ``summary.json`` record it (:func:`setup_record`).
    """
    from diffwmr import book, identified, user_reference

    setup = book.closed_loop_example(example, example_where)
    dt = table.get("dt") or setup.dt
    reference, q0, span, source = setup.reference, setup.q0, setup.steps * setup.dt, None
    if table.get("reference") is not None:
        nominal = model.nominal if model is not None else setup.model
        rim = _rim_speed(nominal, wheel_speed_max)
        ref = user_reference.load(
            table["reference"],
            table.get("smoothing") or 0.0,
            table.get("profile"),
            table.get("path_topic"),
            rim,
            getattr(nominal, "L", None),
        )
        reference, q0, span, source = ref.reference, ref.start, ref.span, ref.record
    duration = table.get("duration") or span
    if source is not None and duration > span * (1 + 1e-9) + dt:
        raise ValueError(
            f"config key {where}.duration = {duration:g} s is longer than the reference "
            f"{table['reference']}'s span {span:g} s"
        )
    steps = max(int(round(duration / dt)), 1)
    q0 = [float(x) for x in (table.get("q0") or q0)]
    integrator = table.get("integrator") or DEFAULT_INTEGRATOR
    simulate_options = {**setup.options, "integrator": integrator}
    setup = setup._replace(
        dt=dt, steps=steps, q0=_jnp_array(q0), reference=reference, options=simulate_options
    )
    if model is not None:
        setup = identified.apply(setup, model)
    if controller is not None:
        setup = build_controller(controller, dict(options or {}), setup, options_where)
    return setup, setup_record(setup, example, table, source, model)


def _jnp_array(values):
    import jax.numpy as jnp

    return jnp.asarray(values, dtype=jnp.result_type(float))


def _rim_speed(nominal, wheel_speed_max):
    """The rim-speed limit (m/s) of a differential drive's slower wheel at
    ``wheel_speed_max`` (rad/s, scalar or (right, left)); ``None`` without one."""
    if wheel_speed_max is None or not hasattr(nominal, "radii"):
        return None
    limits = wheel_speed_max if isinstance(wheel_speed_max, list) else [wheel_speed_max] * 2
    return float(min(w * r for w, r in zip(limits, nominal.radii)))


def _builtin(reference):
    """A built-in reference's record: its type and fields."""
    fields = getattr(reference, "_asdict", None)
    params = {k: _plain(v) for k, v in fields().items()} if fields else None
    return {"builtin": type(reference).__name__, "params": params}


def _plain(value):
    import numpy as np

    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


def setup_record(setup, example, table, source=None, model=None):
    """What a set-up is, for ``result.json`` and ``summary.json`` (``setup``): the example,
    ``dt`` (s), ``duration`` (s) and ``steps``, ``q0``, the reference (a file's path and
    sha256, or the built-in's name and parameters), the integrator, the identified model
    (its file and the sha256 of its contents) and the actuator's limits."""
    from diffwmr import feasibility

    return {
        "example": str(example),
        "dt": float(setup.dt),
        "duration": float(setup.steps * setup.dt),
        "steps": int(setup.steps),
        "q0": [float(x) for x in _plain(setup.q0)],
        "reference": source if source is not None else _builtin(setup.reference),
        "integrator": setup.options.get("integrator", "euler"),
        "model": None
        if model is None
        else {"path": table.get("model"), "sha256": model_digest(model)},
        "limits": feasibility.limits_of(setup),
        "table": copy.deepcopy(dict(table)),
    }


def model_digest(model):
    """The sha256 of an identified model's parameters, nominal and σ (what the set-up uses)."""
    import hashlib
    import json

    data = {"name": model.name, "params": model.params, "std": model.std,
            "nominal": model.nominal._asdict(), "lag": model.lag,
            "sample_time": model.sample_time}
    text = json.dumps(data, sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()


def model_conditions(scenarios, model, dt, k=3.0, integrator=DEFAULT_INTEGRATOR, explicit=()):
    """``(scenarios, sources)``: the resolved ``[scenarios]`` table with the identified
    ``model``'s conditions (:func:`diffwmr.identified.conditions`, ±``k`` σ) in the keys the
    user did not give (``explicit``, which win: ``delay`` and ``delay_time`` as one), and
    ``{key: "model ±k σ" | "model" | "given"}`` saying where each came from."""
    from diffwmr import identified

    given = set(explicit)
    if given & {"delay", "delay_time"}:
        given |= {"delay", "delay_time"}
    scenarios, sources = dict(scenarios), {}
    for key, value in identified.conditions(model, dt, k, integrator=integrator).items():
        if key in given:
            sources[key] = "given"
        else:
            scenarios[key] = value
            sources[key] = f"model ±{k:g} σ" if key == "mismatch" else "model"
    return scenarios, sources
