"""What several subcommands share: the ``--out`` check, removing a run's files, the
``--seed`` type, and the one line that describes a ``[scenarios]`` table."""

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


def describe_conditions(conditions):
    """One line of a ``[scenarios]`` table: the entries that are set (the counts left out)."""
    shown = {k: v for k, v in conditions.items() if v is not None and not k.startswith("n_")}
    return ", ".join(f"{k} = {json.dumps(v)}" for k, v in shown.items())
