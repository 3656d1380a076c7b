"""A tuning run's gains (``result.json``) as a ROS 2 parameters file,
``NODE: {ros__parameters: {gain: value}}``, which a controller node loads at start
(``ros2 run PKG NODE --ros-args --params-file FILE.yaml``, or ``parameters=[FILE.yaml]`` in
a launch file); ``diffwmr export`` writes it.

Every field of the gains (``all_gains``; a hand-written result's ``gains``) becomes one
parameter (a nested one, as a residual law's ``base``, is named ``base.zeta``): a number a
``double`` (always written with a decimal point, so YAML 1.1 and 1.2 loaders and ROS type it
as one), a vector a ``double_array``; a matrix or higher array is flattened in row-major
order, with its shape as the integer array ``NAME_shape``. Beside the gains, the file says
what they hold for (issue 39): ``controller`` (the law's registry name, a string) and
``control_period`` (s, the sampling time the gains were tuned at: the result's
``setup.dt``, else its book example's ``dt``), and a comment line quotes the law's book
section (its factory's summary line). Two values that would get one name are refused.
"""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np

from diffwmr.montecarlo.config import read_json

NODE = re.compile(r"/\*\*|/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")
"""A ROS 2 node name, optionally in a namespace (``/robot/controller``), or ``/**`` (every
node)."""
PARAMETER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
"""A ROS 2 parameter name; a nested gain (a residual law's ``base``) is ``base.zeta``."""
YAML11_WORDS = set(
    "y Y yes Yes YES n N no No NO true True TRUE false False FALSE on On ON off Off OFF "
    "null Null NULL".split()
)
"""Names that YAML 1.1 reads as booleans or null unless quoted."""


def read_gains(path):
    """``(gains, result)`` of a tuning ``result.json`` (or of the run directory holding it):
    ``{name: number or nested list}``; ValueError naming the file and gain for anything that
    is not a finite number."""
    if os.path.isdir(path):
        path = os.path.join(path, "result.json")
    result = read_json(path, "tuning result")
    gains = result.get("all_gains", result.get("gains"))
    if not isinstance(gains, dict) or not gains:
        raise ValueError(f'{path}: expected a tuning result with "all_gains" {{name: value}}')
    try:
        gains = _flat(gains)
        parameters({k: v for k, v in gains.items() if _finite(v)})
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    for name, value in gains.items():
        if not PARAMETER.fullmatch(name):
            raise ValueError(f"{path}: gain {name!r} is not a valid ROS 2 parameter name")
        if not _finite(value):
            raise ValueError(
                f"{path}: gain {name} must be a finite number or array, got {value!r:.80}"
            )
    return gains, result


def _finite(value):
    """Whether ``value`` is a finite number or a non-empty array of them (an integer too
    large for a float is not)."""
    try:
        array = np.asarray(value, float)
    except (TypeError, ValueError, OverflowError):
        return False
    return array.size > 0 and bool(np.all(np.isfinite(array)))


def _flat(gains, prefix="", out=None):
    """``{name: value}`` with a nested table's entries named ``table.name``; ValueError when
    two entries get one name (``{"base": {"zeta": 1}, "base.zeta": 2}``)."""
    out = {} if out is None else out
    for name, value in gains.items():
        if isinstance(value, dict):
            _flat(value, f"{prefix}{name}.", out)
        else:
            _claim(out, f"{prefix}{name}", value)
    return out


def _claim(out, name, value):
    """``out[name] = value``, refused when ``name`` is taken: no value is dropped."""
    if name in out:
        raise ValueError(
            f"gains: two values would be exported as {name!r}; rename one of them"
        )
    out[name] = value


def parameters(gains):
    """``{parameter: number or flat list}`` of the gains (module docstring); ValueError when
    a matrix's ``NAME_shape`` is the name of another gain."""
    out = {}
    for name, value in gains.items():
        array = np.asarray(value)
        if array.ndim > 1:
            _claim(out, name, [float(x) for x in array.ravel()])
            _claim(out, f"{name}_shape", list(array.shape))
        elif array.ndim == 1:
            _claim(out, name, [float(x) for x in array])
        else:
            _claim(out, name, float(value))
    return out


def control_period(result, path="result.json"):
    """The control period (s) the result's gains hold for: ``result["setup"]["dt"]`` when
    the result records its set-up, else its book example's ``dt``; ValueError naming
    ``path`` when it records neither, or a period that is not a positive finite number."""
    setup = result.get("setup")
    if isinstance(setup, dict) and "dt" in setup:
        dt = setup["dt"]
        number = isinstance(dt, (int, float)) and not isinstance(dt, bool) and _finite(dt)
        if not number or dt <= 0:
            raise ValueError(f"{path}: setup.dt must be a positive number (s), got {dt!r:.40}")
        return float(dt)
    if "example" not in result:
        raise ValueError(
            f"{path}: records neither setup.dt nor a book example: the control period the "
            "gains hold for is unknown"
        )
    from diffwmr import book

    try:
        return float(book.closed_loop_example(str(result["example"]), f"{path}: example").dt)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def law_summary(controller):
    """The summary line of the registered law ``controller``'s factory (it cites the book's
    section or example), or ``None`` for a name that is not registered."""
    from diffwmr.controllers import REGISTRY

    doc = getattr(REGISTRY.get(controller), "__doc__", None) or ""
    lines = doc.strip().splitlines()
    return lines[0].rstrip(":").replace("``", "") if lines else None


def ros_params(gains, node, comment="", controller=None, period=None):
    """The YAML text of the parameters file for ``node`` (written by hand: a mapping of
    numbers and flow sequences needs no YAML library); ``controller`` (the law's name) and
    ``period`` (s), when given, are the fields ``controller`` and ``control_period``."""
    if not NODE.fullmatch(node):
        raise ValueError(
            f"--node must be a ROS 2 node name (letters, digits, _; a /namespace/ prefix; or "
            f"/**), got {node!r}"
        )
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"{_key(node)}:", "  ros__parameters:"]
    fields = {}
    if controller is not None:
        fields["controller"] = json.dumps(str(controller))  # a YAML double-quoted string
    if period is not None:
        fields["control_period"] = _scalar(float(period))
    for name, value in parameters(gains).items():
        text = f"[{', '.join(map(_scalar, value))}]" if isinstance(value, list) else _scalar(value)
        _claim(fields, name, text)
    lines += [f"    {_key(name)}: {text}" for name, text in fields.items()]
    return "\n".join(lines) + "\n"


def _key(name):
    return f'"{name}"' if name in YAML11_WORDS else name


def _scalar(x):
    """A float as its shortest round-tripping decimal with a point (``1.0e-05``, never
    ``1e-05``, which YAML 1.1 reads as a string); an int as itself."""
    if isinstance(x, int):
        return str(x)
    if not math.isfinite(x):
        raise ValueError(f"a parameter value must be finite, got {x}")
    text = repr(float(x))
    mantissa, e, exponent = text.partition("e")
    return (mantissa if "." in mantissa else mantissa + ".0") + e + exponent
