"""Every field of :class:`~diffwmr.scenarios.ScenarioSpec`, declared once.

A :class:`Field` holds all of one field: name, shape, unit, docstring line, default,
``[scenarios]`` config entry, check, resolve (to the float arrays that the draw takes),
reading from a config, and random draw. Built from :data:`FIELDS`: ``ScenarioSpec``
(:func:`spec_type`), :mod:`diffwmr.scenarios`' ``check``, ``resolve`` and ``draw``,
``diffwmr.config.SCENARIOS`` and ``scenario_spec``, and the ``[scenarios]`` rows of
docs/REFERENCE.md (:func:`docs_rows`).

Keys: a field draws from its own key, ``fold_in(key, zlib.crc32(name))`` of the scenario's
key (:func:`field_keys`), so that adding or removing a field changes no other field's draw;
the fields older than this rule keep their streams of the ``split(key, 6)`` they shared
(:data:`LEGACY_STREAMS`), so that every committed result reproduces bit for bit.

A new field: append its :class:`Field` to :data:`FIELDS` (a noise σ: copy ``process_std``; a
random draw: ``reference``) and paste what ``python -m diffwmr.scenario_fields`` prints into
docs/REFERENCE.md; tests/test_scenario_fields.py adds one.
"""

from __future__ import annotations

import collections
import numbers
import textwrap
import zlib
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import scenario_actuator as act
from diffwmr import schema as cfg
from diffwmr.models import DiffDrive, WheelMismatch
from diffwmr.scenario_actuator import ACTUATOR_SCHEMA
from diffwmr.validation import check_instance, check_known, check_needs, check_range, check_vector

STANDARD_MISMATCH = {
    "DiffDrive": {"L": 0.1, "r": 0.05},
    "WheelMismatch": {"L": 0.1, "r_right": 0.05, "r_left": 0.05},  # an identified plant
    "Ackermann": {"d": 0.1},
}
"""Relative half-widths of the plant's parameters when ``scenarios.mismatch`` is not given:
±10 % track width and ±5 % wheel radius (each wheel's), or ±10 % wheelbase (0: none)."""

def _as_given(value, setup):  # a config's value as a spec's: a list becomes a tuple
    return tuple(value) if isinstance(value, list) else value


class Field(NamedTuple):
    """One field of a scenario spec.

    Attributes:
        name: the spec's attribute and the ``[scenarios]`` config key.
        shape: the shape of its numbers, e.g. ``(3,)``; ``None``: not an array of numbers.
        unit: the unit of its entries, e.g. ``"m, m, rad"`` (``""``: none, or relative).
        doc: what it is, in the spec's docstring (after the shape) and the docs table (the
            unit added to both).
        default: its value in a spec that does not give it: no spread.
        schema: its ``[scenarios]`` entry, a :class:`~diffwmr.config.Leaf` (a dict of them: a
            sub-table) whose default is the standard conditions' (``STANDARD_SCENARIOS``).
        check: ``check(value, setup)`` raises ValueError (through :mod:`diffwmr.validation`)
            naming what is wrong with ``value`` for ``setup``.
        resolve: ``resolve(value, setup)``: the checked ``value`` as ``draw`` takes it, every
            spread a float array (traced in compiled studies; the rest is static).
        draw: ``draw(value, setup, key, scenario)``: the ``scenario`` with the effect of the
            resolved ``value`` (not ``None``), drawn from the field's own ``key``.
        from_config: ``from_config(value, setup)``: the spec's value of the resolved config
            value (``None``: absent, and returned: the default).
        detail: the rest of its docstring entry (the Python API), not in the docs table.
        shown_default: the docs table's default when it is not the schema's.
    """

    name: str
    shape: tuple | None
    unit: str
    doc: str
    default: Any
    schema: Any
    check: Callable
    resolve: Callable
    draw: Callable
    from_config: Callable = _as_given
    detail: str = ""
    shown_default: str = ""


# The streams of the one ``split(key, 6)`` that the older fields and the rollout's noise key
# shared before each field had its own key: kept, for every committed result to reproduce bit
# for bit. Closed: every other field's key is ``fold_in(key, crc32(name))``.
LEGACY_STREAMS = {"q0_box": 0, "q0_std": 1, "mismatch": 2, "delay": 4, "reference": 5}
NOISE_STREAM = 3  # the rollout's noise key, :class:`~diffwmr.scenarios.Scenario` ``key``


def field_keys(key, names):
    """``(noise key, {name: key})``: the rollout's noise key and each field's own key, of a
    scenario's ``key``: its legacy stream (:data:`LEGACY_STREAMS`), else ``fold_in(key,
    zlib.crc32(name as UTF-8))``."""
    legacy = jax.random.split(key, 6)
    own = lambda name: jax.random.fold_in(key, zlib.crc32(name.encode()))
    keys = {n: legacy[LEGACY_STREAMS[n]] if n in LEGACY_STREAMS else own(n) for n in names}
    return legacy[NOISE_STREAM], keys


_float, _floats = act.float_dtype, act.as_floats  # (the float dtype; float arrays, None kept)


# --- spreads: vectors of numbers --------------------------------------------------------------


def _spread(name, n, unit, doc, standard=None, default=None, draw=None, noise=None):
    """A field of ``n`` numbers ``>= 0`` (``standard``: the standard conditions'): ``draw``,
    or with ``noise``, the σ of that :class:`~diffwmr.Noise` component (drawn in the rollout
    from the scenario's noise key)."""

    def check(value, setup):
        if value is not None or default is not None:
            check_vector(name, value, n, noun="finite numbers", batched=False)

    def place(value, setup, key, scenario):
        sigma = {noise: jnp.asarray(value, _float())}
        return scenario._replace(noise=scenario.noise._replace(**sigma))

    schema = cfg.vector(n, standard, 0, unit=unit)
    # a noise σ of zeros is an absent stage: the rollout draws nothing (diffwmr._noise)
    resolve = lambda value, setup: _floats(value) if not noise or np.any(value) else None
    return Field(name, (n,), unit, doc, default, schema, check, resolve, place if noise else draw)


def _start(noise):
    """The draw of a spread of the start: ``q0 + spread * noise(key, (3,), dtype)``."""

    def draw(spread, setup, key, scenario):
        dtype = _float()
        return scenario._replace(q0=scenario.q0 + jnp.asarray(spread, dtype) * noise(key, dtype))

    return draw


Q0_BOX = _spread(
    "q0_box",
    3,
    "m, m, rad",
    "half-widths of a uniform box about the nominal start",
    [0.3, 0.3, 2.0],
    (0.0, 0.0, 0.0),
    _start(lambda key, dtype: jax.random.uniform(key, (3,), dtype, -1.0, 1.0)),
)
Q0_STD = _spread(
    "q0_std",
    3,
    "m, m, rad",
    "standard deviations of a Gaussian about the nominal start",
    default=(0.0, 0.0, 0.0),
    draw=_start(lambda key, dtype: jax.random.normal(key, (3,), dtype)),
)
MEASUREMENT_STD = _spread(
    "measurement_std",
    3,
    "m, m, rad",
    "measurement noise σ per pose component",
    [0.01, 0.01, 0.02],
    noise="measurement",
)
SLIP_STD = _spread(
    "slip_std", 2, "", "relative wheel-slip σ on the applied ``(v, ω)``", [0.05, 0.05], noise="slip"
)
PROCESS_STD = _spread(
    "process_std",
    3,
    "m/√s, m/√s, rad/√s",
    "intensity of a Brownian disturbance of the pose",
    noise="process",
)


# --- the plant's mismatch ---------------------------------------------------------------------


def _fields_of(tree, what):
    check_needs(what, "NamedTuple fields to perturb them by name", hasattr(tree, "_fields"))
    return tree._fields


def _perturbed_fields(model):
    """The plant's parameters a mismatch may perturb: its fields that are set (an identified
    :class:`WheelMismatch` plant: those of its ``plant``)."""
    model = model.plant if isinstance(model, WheelMismatch) else model
    return [f for f in _fields_of(model, "the model") if getattr(model, f) is not None]


def _mismatch(mismatch, model):
    """``{field: h}`` of the plant parameters to perturb (validated)."""
    fields = _perturbed_fields(model)
    check_instance("mismatch", mismatch, (numbers.Real, dict), "a number or a dict")
    if isinstance(mismatch, numbers.Real):
        # (a plant with both wheels' radii set: ``r`` is their common factor, not perturbed
        # once more by a spread meant for every parameter)
        own = {"r_right", "r_left"} <= set(fields)
        spreads = dict.fromkeys([f for f in fields if not (own and f == "r")], float(mismatch))
    else:
        spreads = dict(mismatch)
    for name, h in spreads.items():
        check_known("mismatch parameter", name, fields)
        check_range(f"mismatch[{name!r}]", h, 0.0, 1.0, open_high=True)
    return {name: h for name, h in spreads.items() if h > 0}


def _draw_mismatch(spreads, setup, key, scenario):
    if not spreads:
        return scenario
    dtype = _float()
    nominal = setup.model
    identified = isinstance(nominal, WheelMismatch)
    base = nominal.plant if identified else nominal
    fields = _perturbed_fields(base)
    draws = jax.random.uniform(key, (len(fields),), dtype, -1.0, 1.0)
    factors = {f: 1.0 + spreads.get(f, 0.0) * draw for f, draw in zip(fields, draws)}
    if "r" in spreads:  # the common radius: it scales each wheel's own radius too
        for f in ("r_right", "r_left"):
            if f in factors:
                factors[f] = factors[f] * factors["r"]
    model = base._replace(**{f: jnp.asarray(getattr(base, f), dtype) * factors[f] for f in fields})
    if identified:
        model = WheelMismatch(nominal.nominal, model)
    elif isinstance(nominal, DiffDrive):
        model = WheelMismatch(nominal, model)
    return scenario._replace(model=model)


MISMATCH = Field(
    "mismatch",
    None,
    "",
    "the plant's parameters off the controller's nominal model, each by a uniform relative "
    "factor ``1 ± h``: one ``h`` for every parameter, or a table of ``h`` by parameter "
    "(``0``: none)",
    0.0,
    cfg.Leaf("number_or_table", None, "a number or a table {parameter = half-width}"),
    lambda value, setup: _mismatch(value, setup.model),
    lambda value, setup: {f: _floats(h) for f, h in _mismatch(value, setup.model).items()},
    _draw_mismatch,
    lambda value, setup: (
        STANDARD_MISMATCH.get(type(setup.model).__name__, 0.0) if value is None else value
    ),
    detail='E.g. ``{"L": 0.1, "r": 0.05}`` (±10 % track width, ±5 % wheel radius of a '
    ':class:`~diffwmr.DiffDrive`) or ``{"d": 0.1}`` (wheelbase of an '
    ":class:`~diffwmr.Ackermann`); on a plant with each wheel's radius set (an identified "
    "one) ``r`` is their common factor and scales both. The controller keeps the nominal "
    "model; a differential drive's commands reach the plant through its wheels "
    "(:class:`~diffwmr.models.WheelMismatch`).",
    shown_default="`STANDARD_MISMATCH`",
)


# --- the actuator and its delay (their functions: diffwmr.scenario_actuator) ----------------


DELAY = Field(
    "delay",
    (2,),
    "control steps",
    "``(lo, hi)``: the actuator delay, uniform over the integers ``lo … hi``",
    None,
    cfg.vector(
        2, list(act.STANDARD_DELAY), 0, integral=True,
        allowed="[lo, hi] integers with 0 <= lo <= hi (steps)",
    ),  # fmt: skip
    act.check_delay,
    lambda delay, setup: act.delay_range(delay),
    act.draw_delay,
)
ACTUATOR = Field(
    "actuator",
    None,
    "",
    "the actuator of every scenario, replacing the set-up's: saturation ``u_max`` (``inf``: "
    "none), rate limits ``rate_max`` (per s), lag constants ``tau`` (s), a differential "
    "drive's wheel limits ``wheel_speed_max`` (rad/s) and ``wheel_accel_max`` (rad/s²), a "
    "car's ``steer_rate_max`` (rad/s), and delay, which a ``delay`` range replaces",
    None,
    ACTUATOR_SCHEMA,
    act.check_actuator,
    act.resolve_actuator,
    act.draw_actuator,
    act.actuator_from_config,
    detail="An :class:`~diffwmr.Actuator`; ``None`` keeps the set-up's (a config's keys "
    "not given keep the set-up's).",
)


# --- the reference ----------------------------------------------------------------------------


def _reference_offsets(offsets, reference):
    if not offsets:
        return {}
    fields = _fields_of(reference, "the reference")
    for name, h in offsets.items():
        numeric = [f for f in fields if not isinstance(getattr(reference, f), bool)]
        check_known("reference field", name, numeric)
        check_range(f"reference[{name!r}]", h, 0.0, open_high=True)
    return dict(offsets)


def _draw_reference(offsets, setup, key, scenario):
    if not offsets:
        return scenario
    reference = setup.reference
    fields = reference._fields
    draws = jax.random.uniform(key, (len(fields),), _float(), -1.0, 1.0)
    offset = {f: getattr(reference, f) + h * draws[fields.index(f)] for f, h in offsets.items()}
    return scenario._replace(reference=reference._replace(**offset))


REFERENCE = Field(
    "reference",
    None,
    "",
    "uniform absolute offsets ``± h`` of the reference's numeric fields, a table of ``h`` by field",
    None,
    cfg.table(),
    lambda value, setup: _reference_offsets(value, setup.reference),
    lambda value, setup: {
        f: _floats(h) for f, h in _reference_offsets(value, setup.reference).items()
    },
    _draw_reference,
    detail='E.g. ``{"x0": 0.05, "ax": 0.1}`` for a :class:`~diffwmr.references.FigureEight`.',
)


DELAY_TIME = Field(
    "delay_time",
    (2,),
    "",
    "``(lo, hi)`` (s): the actuator delay uniform on the interval ``lo … hi``, in fractions of "
    "a control step (needs the set-up's integrator ``exact``); it replaces a ``delay`` range "
    "that is the standard one or ``[0, 0]``, another is refused",
    None,
    cfg.vector(2, None, 0, unit="s, lo <= hi"),
    act.check_delay_time,
    act.resolve_delay_time,
    act.draw_delay_time,
)


# fmt: off
FIELDS = (Q0_BOX, Q0_STD, MEASUREMENT_STD, SLIP_STD, MISMATCH, PROCESS_STD, DELAY, ACTUATOR,
          REFERENCE, DELAY_TIME)
# fmt: on
"""The fields of :class:`~diffwmr.scenarios.ScenarioSpec`, in its order (append, never insert:
a spec may be built from positional arguments)."""


# --- what is built from them ------------------------------------------------------------------


def _entry(field):
    """``field``'s text: its doc and unit."""
    return field.doc + (f" ({field.unit})" if field.unit else "")


def spec_type(fields, name, doc, module=None):
    """A NamedTuple class of ``fields`` (their names, order and defaults), its docstring
    ``doc`` followed by each field's entry, and ``_declared``: the fields, which
    :mod:`diffwmr.scenarios`' ``check``, ``resolve`` and ``draw`` and
    ``diffwmr.config.scenario_spec`` go through."""
    cls = collections.namedtuple(
        name, [f.name for f in fields], defaults=[f.default for f in fields], module=module
    )
    lines = [doc, "", "Attributes:"]
    for f in fields:
        shape = f"{f.shape} " if f.shape else ""
        text = f"{f.name}: {shape}{_entry(f)}." + (f" {f.detail}" if f.detail else "")
        lines += textwrap.wrap(text, 88, initial_indent="    ", subsequent_indent="        ")
    cls.__doc__ = "\n".join(lines)
    cls.__annotations__ = dict.fromkeys(cls._fields, Any)
    cls._declared = tuple(fields)
    return cls


def _shown(value):
    return "–" if value is None else f"`{value}`"


def docs_rows(fields=FIELDS):
    """The ``[scenarios]`` rows of the config table of docs/REFERENCE.md, one a field (a
    sub-table: its keys and their defaults)."""
    rows = []
    for f in fields:
        if isinstance(f.schema, dict):
            first, *rest = f.schema
            key = f"`[scenarios.{f.name}] {first}`" + "".join(f", `{k}`" for k in rest)
            default = ", ".join(_shown(leaf.default) for leaf in f.schema.values())
        else:
            key = f"`[scenarios] {f.name}`"
            default = f.shown_default or _shown(f.schema.default)
        rows.append(f"| {key} | {default} | {_entry(f).replace('``', '`')} |")
    return rows


if __name__ == "__main__":
    print("\n".join(docs_rows()))
