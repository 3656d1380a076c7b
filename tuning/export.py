"""A tuning run's gains (``result.json``) as a ROS 2 parameters file,
``NODE: {ros__parameters: {gain: value}}``, which a controller node loads at start
(``ros2 run PKG NODE --ros-args --params-file FILE.yaml``, or ``parameters=[FILE.yaml]`` in
a launch file); ``diffwmr export`` writes it.

Every field of the gains (``all_gains``; a hand-written result's ``gains``) becomes one
parameter (a nested one, as a residual law's ``base``, is named ``base.zeta``): a number a
``double`` (always written with a decimal point, so YAML 1.1 and 1.2 loaders and ROS type it
as one), a vector a ``double_array``; a matrix or higher array is flattened in row-major
order, with its shape as the integer array ``NAME_shape``.
"""

from __future__ import annotations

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
    gains = _flat(gains)
    for name, value in gains.items():
        if not PARAMETER.fullmatch(name):
            raise ValueError(f"{path}: gain {name!r} is not a valid ROS 2 parameter name")
        try:
            array = np.asarray(value, float)
        except (TypeError, ValueError):
            array = None
        if array is None or array.size == 0 or not np.all(np.isfinite(array)):
            raise ValueError(
                f"{path}: gain {name} must be a finite number or array, got {value!r:.80}"
            )
    return gains, result


def _flat(gains, prefix=""):
    """``{name: value}`` with a nested table's entries named ``table.name``."""
    out = {}
    for name, value in gains.items():
        if isinstance(value, dict):
            out |= _flat(value, f"{prefix}{name}.")
        else:
            out[f"{prefix}{name}"] = value
    return out


def parameters(gains):
    """``{parameter: number or flat list}`` of the gains (module docstring)."""
    out = {}
    for name, value in gains.items():
        array = np.asarray(value)
        if array.ndim > 1:
            out[name] = [float(x) for x in array.ravel()]
            out[f"{name}_shape"] = list(array.shape)
        elif array.ndim == 1:
            out[name] = [float(x) for x in array]
        else:
            out[name] = float(value)
    return out


def ros_params(gains, node, comment=""):
    """The YAML text of the parameters file for ``node`` (written by hand: a mapping of
    numbers and flow sequences needs no YAML library)."""
    if not NODE.fullmatch(node):
        raise ValueError(
            f"--node must be a ROS 2 node name (letters, digits, _; a /namespace/ prefix; or "
            f"/**), got {node!r}"
        )
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"{_key(node)}:", "  ros__parameters:"]
    for name, value in parameters(gains).items():
        text = f"[{', '.join(map(_scalar, value))}]" if isinstance(value, list) else _scalar(value)
        lines.append(f"    {_key(name)}: {text}")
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
