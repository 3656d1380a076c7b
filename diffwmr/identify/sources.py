"""The times and sources of a bag's topics for :mod:`~diffwmr.identify.bags`: which clock
times them (header stamps or receive times, ``--clock``), a pose topic that mixes frames,
and logs given twice."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from .logs import MIN_SAMPLES

SUFFIXES = (".mcap", ".db3", ".bag")
CLOCKS = ("auto", "header", "receive")
CLOCK_TOLERANCE = 1.0
"""How far (s) header stamps may wander from their receive times (beyond a constant
latency) for ``--clock auto`` to trust them."""


def _header_times(messages):
    """The header stamps (int ns) of a topic's messages; None without headers."""
    stamps = [_stamp(m) for _, _, m in messages]
    if any(s is None for s in stamps):
        return None
    return np.array([s.sec * 1_000_000_000 + s.nanosec for s in stamps], np.int64)


def _has_stamps(messages):
    stamps = _header_times(messages)
    return stamps is not None and bool(np.any(stamps != 0))


def _stamp_problem(messages):
    """Why a topic's header stamps cannot be its times (None: they can)."""
    stamps = _header_times(messages)
    n = len(messages)
    unset = int(np.sum(stamps == 0))
    if unset:
        return f"{unset} of {n} header stamps are unset (0)"
    repeat = int(np.sum(np.diff(stamps) <= 0))
    if repeat:
        return f"header stamps repeat or go back in {repeat} of {n} messages"
    latency = 1e-9 * (np.array([r for r, _, _ in messages], np.int64) - stamps)
    if np.ptp(latency) > CLOCK_TOLERANCE:
        return (
            f"header stamps and receive times drift apart by {np.ptp(latency):.3g} s "
            f"(more than {CLOCK_TOLERANCE:g} s)"
        )
    return None


def choose_clock(path, topics, clock):
    """``"header"`` or ``"receive"``: the times of the bag's ``topics`` ({topic: messages})
    under ``clock`` (module docstring); ``"auto"`` warns when it falls back."""
    for topic, messages in topics.items():
        if len(messages) < MIN_SAMPLES:
            raise ValueError(
                f"{path}: topic {topic} has {len(messages)} messages; a log needs at least "
                f"{MIN_SAMPLES}"
            )
    if clock == "receive":
        return clock
    stamped = {t: m for t, m in topics.items() if _has_stamps(m)}
    problems = {t: p for t, m in stamped.items() if (p := _stamp_problem(m)) is not None}
    if not problems:
        return "header"
    topic, problem = next(iter(problems.items()))
    if clock == "header":
        raise ValueError(
            f"{path}: topic {topic}: {problem}: --clock header cannot time it; --clock "
            "receive (or auto) uses the receive times"
        )
    warnings.warn(f"{path}: topic {topic}: {problem}: using receive times", stacklevel=3)
    return "receive"


def times(path, topic, messages, clock="header"):
    """Times (int ns), ``(type, message)`` of one topic's messages and the times' source:
    the header stamps (``clock`` ``"header"``, a topic with headers), else the receive
    times."""
    stamps = _header_times(messages) if clock == "header" else None
    if stamps is not None and 0 < int(np.sum(stamps == 0)) < len(stamps):
        raise ValueError(
            f"{path}: topic {topic}: {int(np.sum(stamps == 0))} of {len(stamps)} header "
            "stamps are unset (0); its times would mix header stamps and receive times"
        )
    if stamps is not None and np.all(stamps == 0):
        stamps = None
    times = [r for r, _, _ in messages] if stamps is None else stamps
    clock = "receive times" if stamps is None else "header stamps"
    return np.array(times, np.int64), [(kind, m) for _, kind, m in messages], clock


def check_frames(path, topic, messages):
    """Refuse a pose topic whose messages name several frames (two sources on one topic)."""
    frames = {}
    for _, _, m in messages:
        header = getattr(m, "header", None)
        if header is not None:
            frames[header.frame_id] = frames.get(header.frame_id, 0) + 1
    if len(frames) > 1:
        listing = ", ".join(f"{f or '(none)'} ({n})" for f, n in sorted(frames.items()))
        raise ValueError(
            f"{path}: topic {topic}: its poses come in {len(frames)} frames, {listing}: two "
            "sources on one topic; give a topic of one frame"
        )


def check_distinct(paths):
    """Refuse a log given twice, by its resolved path or by its content (a bag directory
    and its storage file): it would count twice and shrink every σ by √2."""
    import hashlib

    seen = {}
    for path in paths:
        real = os.path.realpath(path)
        parts = (
            sorted(str(p) for p in Path(real).iterdir() if p.suffix in SUFFIXES)
            if os.path.isdir(real)
            else [real]
        )
        for part in filter(os.path.isfile, parts):
            digest = hashlib.sha256()
            with open(part, "rb") as f:
                for block in iter(lambda: f.read(2**20), b""):
                    digest.update(block)
            key = digest.hexdigest()
            if key in seen:
                raise ValueError(
                    f"--log {seen[key]} and --log {path} are the same log (the same content): "
                    "a log given twice counts twice and shrinks every σ by √2; give it once"
                )
            seen[key] = path
    return paths


def _stamp(message):
    header = getattr(message, "header", None)
    return None if header is None else header.stamp
