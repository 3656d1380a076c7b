"""The schema engine of the one configuration layer (:mod:`diffwmr.config`): :class:`Leaf`
declarations and their constructors, :func:`resolve` of a raw dict against a schema, and the
TOML reader. A module of its own so that the declarations built with it (the scenario fields
of :mod:`diffwmr.scenario_fields`) and the tables built of those (``config.SCENARIOS``) import
in one direction; :mod:`diffwmr.config` re-exports every name.
"""

from __future__ import annotations

import copy
import math
import numbers
import tomllib
from collections.abc import Callable
from typing import Any, NamedTuple

from diffwmr.validation import echo

SEED_LIMIT = 2**32


class Leaf(NamedTuple):
    """One config value: its ``kind``, ``default`` (``None``: absent), and what it allows.

    Attributes:
        kind: ``"int"``, ``"float"``, ``"str"``, ``"vector"`` (a list of
            numbers), ``"table"`` (checked downstream), ``"number_or_table"``,
            ``"number_or_text"``, ``"texts"`` (a list of names).
        default: the value when the key is absent (``None``: absent).
        allowed: the error text of what it allows, e.g. ``"an integer in [1, 10000000]"``.
        test: a predicate on a value of the right kind (``None``: any).
        choices: for a ``"str"``, ``"texts"`` or ``"number_or_text"``: the strings allowed;
            for a ``"vector"`` or a ``"float"``: ``("inf",)`` when infinite entries are allowed.
        length: for a ``"vector"``: the number of entries; for a ``"number_or_text"``: the
            number's ``(low, high)``.
    """

    kind: str
    default: Any = None
    allowed: str = ""
    test: Callable | None = None
    choices: tuple = ()
    length: Any = None


def is_number(x):
    """A real number that is not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def integer(default=None, low=0, high=None):
    """An integer in ``[low, high]`` (``high=None``: no upper bound)."""
    allowed = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"
    return Leaf("int", default, allowed, lambda v: v >= low and (high is None or v <= high))


def number(default=None, low=None, high=None, strict=False, unit="", infinite_ok=False):
    """A finite number (or ``inf`` if ``infinite_ok``) ``> low`` (``strict``) or ``>= low``,
    and ``<= high``."""
    parts = []
    if low is not None:
        parts.append(f"{'>' if strict else '>='} {low}")
    if high is not None:
        parts.append(f"<= {high}")
    allowed = ("a number" if infinite_ok else "a finite number") + (
        " " + " and ".join(parts) if parts else ""
    )
    allowed += f" ({unit})" if unit else ""

    def test(v):
        above = low is None or (v > low if strict else v >= low)
        return above and (high is None or v <= high)

    return Leaf("float", default, allowed, test, choices=("inf",) if infinite_ok else ())


def text(default=None, choices=()):
    """A string, one of ``choices`` if given."""
    return Leaf("str", default, f"one of {list(choices)}" if choices else "a string", None, choices)


def vector(
    length,
    default=None,
    low=None,
    strict=False,
    integral=False,
    unit="",
    infinite_ok=False,
    allowed=None,
):
    """A list of ``length`` finite numbers (``inf`` too if ``infinite_ok``; integers if
    ``integral``), each ``>= low`` (``> low`` if ``strict``); ``allowed``: the error text."""
    what = "integers" if integral else ("numbers" if infinite_ok else "finite numbers")
    bound = "" if low is None else f" {'>' if strict else '>='} {low}"
    if allowed is None:
        allowed = f"{length} {what}{bound}" + (f" ({unit})" if unit else "")

    def test(v):
        if integral and not all(isinstance(x, numbers.Integral) for x in v):
            return False
        if integral and length == 2 and v[0] > v[1]:
            return False
        return low is None or all((x > low) if strict else (x >= low) for x in v)

    return Leaf(
        "vector", default, allowed, test, choices=("inf",) if infinite_ok else (), length=length
    )


def number_or_text(default, low, high, choices, unit=""):
    """A number in ``[low, high]`` or one of the strings ``choices``."""
    allowed = f"a number in [{low}, {high}]" + (f" ({unit})" if unit else "")
    allowed += " or one of " + ", ".join(repr(c) for c in choices)
    return Leaf("number_or_text", default, allowed, None, tuple(choices), (low, high))


def texts(default, choices):
    """A list of distinct strings, each one of ``choices``."""
    return Leaf("texts", default, f"a list of distinct names among {list(choices)}", None, choices)


def table(default=None):
    """A free-form table, checked where it is used (gains bounds, factory options …)."""
    return Leaf("table", default, "a table")


def show_key(key):
    """A config key as an error message prints it: as written, or quoted when it holds
    characters that are not printable (so that the message stays one line)."""
    key = str(key)
    if len(key) > 60:
        return echo(key, 60)
    return key if key.isprintable() else repr(key)


def resolve(config, schema, where=""):
    """Check ``config`` (a dict) against ``schema`` and fill in the defaults.

    Raises:
        ValueError: an unknown key (naming the allowed ones), a value of the wrong kind, a
            non-finite number or a value out of its range — naming the key path.
    """
    if not isinstance(config, dict):
        raise ValueError(f"config [{where.rstrip('.') or 'top level'}] must be a table")
    unknown = sorted(set(config) - set(schema), key=str)
    if unknown:
        key = unknown[0]
        if not where and isinstance(config[key], dict):
            raise ValueError(
                f"unknown config section [{show_key(key)}]; allowed: {', '.join(schema)}"
            )
        table_name = f" in [{where.rstrip('.')}]" if where else ""
        raise ValueError(
            f"unknown config key {where}{show_key(key)}; "
            f"allowed keys{table_name}: {', '.join(schema)}"
        )
    out = {}
    for key, spec in schema.items():
        name = where + key
        if isinstance(spec, dict):
            value = config.get(key)
            if value is None and isinstance(spec, OptionalTable):
                out[key] = None
            else:
                out[key] = resolve({} if value is None else value, spec, name + ".")
        else:
            out[key] = check_leaf(name, spec, config.get(key, copy.deepcopy(spec.default)))
    return out


class OptionalTable(dict):
    """A sub-table schema that is absent (``None``) unless the config gives it."""


def optional(schema):
    """A sub-table that is absent (``None``) unless the config gives it."""
    return OptionalTable(schema)


def check_leaf(name, spec, value):
    """``value`` of the config key ``name`` checked against its :class:`Leaf` (a float
    comes back as a float; ``None`` stays absent)."""
    if value is None:
        return None
    kind = spec.kind
    wrong = None
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            wrong = "an integer"
    elif kind == "float":
        infinite_ok = spec.choices == ("inf",) and is_number(value) and value == math.inf
        if infinite_ok:
            return None  # inf: "no limit", stored as absent (null in JSON, as it round-trips)
        if not is_number(value) or not math.isfinite(value):
            wrong = "a number (finite)"
        else:
            value = float(value)
    elif kind == "str":
        if not isinstance(value, str):
            wrong = "a string"
        elif spec.choices and value not in spec.choices:
            wrong = f"one of {list(spec.choices)}"
    elif kind == "vector":
        finite = (lambda v: not math.isnan(v)) if spec.choices == ("inf",) else math.isfinite
        ok = isinstance(value, list) and all(is_number(v) and finite(v) for v in value)
        if not ok:
            wrong = spec.allowed or "a list of numbers"
        elif spec.length is not None and len(value) != spec.length:
            raise ValueError(
                f"config key {name} must have {spec.length} entries ({spec.allowed}), got "
                f"{echo(value)}"
            )
    elif kind == "table":
        if not isinstance(value, dict):
            wrong = "a table"
    elif kind == "number_or_text":
        low, high = spec.length
        if isinstance(value, str):
            if value not in spec.choices:
                wrong = spec.allowed
        elif not (is_number(value) and low <= value <= high):
            wrong = spec.allowed
        else:
            value = float(value)
    elif kind == "texts":
        ok = isinstance(value, list) and len(set(map(str, value))) == len(value) > 0
        if not ok or not all(isinstance(v, str) and v in spec.choices for v in value):
            wrong = spec.allowed
    elif kind == "number_or_table":
        if not ((is_number(value) and math.isfinite(value)) or isinstance(value, dict)):
            wrong = "a number or a table"
    if wrong is None and spec.test is not None and not spec.test(value):
        wrong = spec.allowed
    if wrong is not None:
        raise ValueError(f"config key {name} must be {wrong}, got {echo(value)}")
    return value


def load_toml(path):
    """The dict of a TOML file; ValueError naming the file for anything unreadable: not
    UTF-8 (binary, UTF-16), invalid TOML, or nested too deeply."""
    with open(path, "rb") as f:
        data = f.read()
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise ValueError(f"{path}: is UTF-16 encoded; save it as UTF-8")
    if b"\x00" in data:
        raise ValueError(f"{path}: is not a text file (it holds NUL bytes); a TOML config is UTF-8")
    try:
        source = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: is not UTF-8 text (byte {err.start}); save it as UTF-8"
        ) from None
    try:
        return tomllib.loads(source)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: invalid TOML: {err}") from None
    except RecursionError:
        raise ValueError(f"{path}: its tables or arrays are nested too deeply") from None
