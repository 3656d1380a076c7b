"""What several subcommands share: the ``--out`` check, removing a run's files, the
``[setup]`` flags of ``tune`` and ``montecarlo``, the ``--seed`` type, and the lines that
describe a ``[scenarios]`` table and the plant's actuator."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path


def check_out(out, files, force=False, resume=None):
    """Refuse an output directory that holds another run's ``files`` (unless ``force`` or
    ``resume``; ``None``: the command cannot resume), or that cannot be written — before
    anything runs."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    found = [f for f in files if (out / f).exists()]
    if found and not (force or resume):
        raise ValueError(
            f"--out {out} holds another run's files ({', '.join(found)}); "
            + ("" if resume is None else "pass --resume to continue that run, ")
            + "--force to overwrite them, or choose another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise PermissionError(f"--out {out} is not writable")


def remove(out, files):
    """Remove ``files`` (names, directories too) from ``out``, in their order."""
    for name in files:
        path = Path(out) / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def seed(text):
    """The ``argparse`` type of a ``--seed``: an integer in ``[0, 2³² − 1]`` (the config
    files' range), so that a huge one is a usage error, not an overflow deep in JAX."""
    from diffwmr.schema import SEED_LIMIT

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r:.40}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(
            f"must be an integer in [0, {SEED_LIMIT - 1}], got {text:.40}"
        )
    return value


def describe_conditions(conditions, sources=None):
    """One line of a ``[scenarios]`` table: the entries that are set (the counts and unset
    sub-table entries left out), each followed by where it came from when ``sources`` (key →
    "model", "given") says."""
    sources = sources or {}
    shown = {k: v for k, v in conditions.items() if v is not None and not k.startswith("n_")}
    shown = {  # a sub-table's unset entries (the set-up's: see the plant line) left out
        k: {i: x for i, x in v.items() if x is not None} if isinstance(v, dict) else v
        for k, v in shown.items()
    }
    return ", ".join(
        f"{k} = {json.dumps(v)}" + (f" ({sources[k]})" if k in sources else "")
        for k, v in shown.items()
    )


def describe_actuator(setup):
    """One line of the nominal plant's actuator: the physical lag τ (s), the delay in
    seconds and in control steps, the wheel limit, the integrator."""
    actuator = setup.options.get("actuator")
    parts = [f"integrator {setup.options.get('integrator', 'euler')}, dt = {setup.dt:g} s"]
    if actuator is not None:
        if actuator.tau is not None:
            parts.append(f"τ = {_number(actuator.tau)} s")
        delay = getattr(actuator.delay, "steps", actuator.delay)
        if delay is not None:
            steps = float(delay)
            parts.append(f"delay = {steps * setup.dt:.4g} s ({steps:g} steps)")
        for key in ("wheel_speed_max", "wheel_accel_max", "steer_rate_max"):
            if getattr(actuator, key, None) is not None:
                parts.append(f"{key} = {_number(getattr(actuator, key))}")
    return "plant: " + ", ".join(parts)


def _number(x):
    import numpy as np

    values = np.atleast_1d(np.asarray(x, dtype=float))
    return ", ".join(f"{v:.4g}" for v in values)


def add_setup_flags(p):
    """The ``[setup]`` flags of ``tune`` and ``montecarlo`` (each replaces its config key)."""
    p.add_argument("--dt", type=float, metavar="S", help="the control period (s): [setup] dt")
    p.add_argument(
        "--duration", type=float, metavar="S", help="the run's length (s): [setup] duration"
    )
    p.add_argument(
        "--reference",
        metavar="FILE",
        help="the reference: a CSV trajectory (t,x,y), CSV waypoints (x,y; timed by "
        "[setup.profile]) or a ROS bag with --path-topic: [setup] reference",
    )
    p.add_argument("--path-topic", metavar="TOPIC", help="the bag's nav_msgs/Path topic")
    p.add_argument(
        "--integrator",
        choices=("exact", "rk4", "euler"),
        help="the plant's integrator (default: exact): [setup] integrator",
    )
    p.add_argument(
        "--allow-infeasible",
        action="store_true",
        help="go on (with a warning) when the reference asks more than the robot's limits",
    )


def setup_flags(args):
    """The ``[setup]`` entries the flags of :func:`add_setup_flags` give."""
    given = {
        "dt": args.dt,
        "duration": args.duration,
        "reference": args.reference,
        "path_topic": args.path_topic,
        "integrator": args.integrator,
    }
    out = {k: v for k, v in given.items() if v is not None}
    if args.allow_infeasible:
        out["feasibility"] = "warn"
    return out


def given_scenario_keys(*raws):
    """The ``[scenarios]`` keys written in raw (unresolved) configs or scenarios files."""
    keys = set()
    for raw in raws:
        table = raw.get("scenarios") if isinstance(raw, dict) else None
        if isinstance(table, dict):
            keys |= set(table)
    return keys
