"""One logged run from any file :mod:`~diffwmr.identify` reads: a ROS bag
(:mod:`~diffwmr.identify.bags`, on its default topics) or a CSV or NPZ log
(:mod:`~diffwmr.identify.logs`). Above both, so that they import one way (bags → logs)."""

from __future__ import annotations

from . import bags
from .logs import read_file


def read_log(path, model="diff_drive", nominal=None):
    """The :class:`~diffwmr.identify.logs.Log` of ``path``: :func:`bags.read_run` for a ROS
    bag (a directory, ``.mcap``, ``.db3`` or ``.bag``), else :func:`logs.read_file`.

    Raises:
        ValueError naming the file (see those two).
    """
    if bags.is_bag(path):
        return bags.read_run(path, model, nominal)
    return read_file(path, model, nominal)
