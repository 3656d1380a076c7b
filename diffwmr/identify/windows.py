"""Windows of logged runs for the multiple-shooting fit of :mod:`~diffwmr.identify.fitting`.

A long log cannot be replayed open-loop from one start pose: its pose frame is corrected on
the way (map-frame localisation shifts it rigidly), and drift adds up. Each log is cut

- at a *frame jump*: a pose change between two samples larger than any command could drive
  in one sample (:func:`jumps`: twice the largest recent commanded speed times the interval,
  plus six times the noise), and
- into windows of about ``window`` s (a log shorter than 1.5 windows is one window);

each window is replayed from its own start pose (fitted, the logged pose its prior: the
first sample's residual), the physical parameters shared. A window after the start of its
log first runs the actuator over :data:`WARMUP` s of its command history with the pose held
(``frozen``), so its lag and delay start where the robot's were.

A pose source that jumps often is no frame correction but two sources on one topic
(:func:`check_single_source` refuses it).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from scipy.ndimage import maximum_filter1d

from .logs import MIN_SAMPLES

DEFAULT_WINDOW = 10.0
"""The default window (s): map-frame logs drift from their open-loop replay within 10–20 s."""
WARMUP = 1.0
"""The command history (s) a window's actuator runs over before its first pose: its lag's
state is exact to ``exp(−WARMUP/τ)`` (7e-3 at τ = 0.2 s)."""
JUMP_SPEED_FACTOR = 2.0
"""A pose step is a jump beyond this many times the largest commanded speed times its interval."""
JUMP_NOISE = 6.0
"""... plus this many noise σ (position m, heading rad; the noise capped at JUMP_NOISE_CAP)."""
JUMP_NOISE_CAP = (0.01, 0.02)
JUMP_SHARE = 0.02
"""A pose source whose steps jump this often (and at least 5 times) interleaves sources."""


class Batch(NamedTuple):
    """Windows padded to one length ``n``: poses ``q`` (W, n, 3) at times ``t`` (W, n) s
    (zero-length intervals past a window's end), ``mask`` (W, n) of its fitted samples,
    ``frozen`` (W, n−1) warm-up intervals, the commands ``u_cmd`` (W, c, 2) held from
    their times ``t_cmd`` (W, c) s; ``log`` (W,) the log of each window and ``index``
    (W, n) the log sample of each of its samples (−1: warm-up or padding)."""

    q: Any
    t: Any
    mask: Any
    frozen: Any
    t_cmd: Any
    u_cmd: Any
    log: Any
    index: Any


def command_times(log):
    """The times (s) of a log's commands: its own (a bag's), else the pose times."""
    return log.t if log.t_u is None else log.t_u


def held_commands(log):
    """The command held at each pose time of ``log`` (n, 2) (zero before the first)."""
    k = np.searchsorted(command_times(log), log.t, side="right") - 1
    return np.where((k >= 0)[:, None], np.asarray(log.u)[np.maximum(k, 0)], 0.0)


def jumps(log, noise, model="diff_drive", span=1.0):
    """Indices k of the pose steps ``[t_k, t_{k+1}]`` of ``log`` that no command can drive:
    a position step beyond ``JUMP_SPEED_FACTOR`` × the largest commanded speed over the
    last ``span`` s and the step × its interval, plus ``JUMP_NOISE`` × the noise (``noise``:
    position, heading σ of :func:`.residuals.log_noise`, capped); for a differential drive,
    a heading step likewise against the commanded yaw rate."""
    t, q = np.asarray(log.t, float), np.asarray(log.q, float)
    dt = np.diff(t)
    held = np.abs(held_commands(log))
    width = 2 * max(1, int(np.ceil(span / max(float(np.median(dt)), 1e-9)))) + 1
    recent = maximum_filter1d(held, width, axis=0, origin=(width - 1) // 2)
    reach = np.maximum(recent[:-1], recent[1:])
    sigma = [min(s, cap) for s, cap in zip(noise, JUMP_NOISE_CAP)]
    step = np.hypot(*np.diff(q[:, :2], axis=0).T)
    out = step > JUMP_SPEED_FACTOR * reach[:, 0] * dt + JUMP_NOISE * sigma[0] + 1e-6
    if model == "diff_drive":
        # headings compared modulo 2π: odometry's yaw wraps at ±π, which is no jump
        turn = np.abs(np.remainder(np.diff(q[:, 2]) + np.pi, 2 * np.pi) - np.pi)
        out |= turn > JUMP_SPEED_FACTOR * reach[:, 1] * dt + JUMP_NOISE * sigma[1] + 1e-6
    return np.flatnonzero(out)


def check_single_source(where, log, noise, model="diff_drive"):
    """ValueError naming ``where`` (a topic or a file) when its poses jump in more than
    :data:`JUMP_SHARE` of their steps: two sources (frames) interleaved on one topic."""
    k = jumps(log, noise, model)
    steps = len(log.t) - 1
    if len(k) >= 5 and len(k) > JUMP_SHARE * steps:
        size = np.hypot(*np.diff(np.asarray(log.q)[:, :2], axis=0)[k].T)
        raise ValueError(
            f"{where}: {len(k)} of {steps} pose steps jump further than the commands could "
            f"drive in one sample (median {np.median(size):.3g} m, largest {size.max():.3g} m): "
            "the poses interleave two sources or frames; give a topic or log of one source"
        )


def spans(log, noise, model, window):
    """``[(first, last)]`` sample indices of the windows of ``log`` (module docstring):
    cut at its jumps, then into ``round(duration / window)`` equal parts (at least one, of
    at least ``2 MIN_SAMPLES`` samples each); pieces with fewer than
    :data:`~.logs.MIN_SAMPLES` samples are left out."""
    t = np.asarray(log.t, float)
    cuts = np.r_[0, jumps(log, noise, model) + 1, len(t)]
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b - a < MIN_SAMPLES:
            continue
        parts = 1 if window is None else int(round((t[b - 1] - t[a]) / window))
        parts = max(1, min(parts, (b - a) // (2 * MIN_SAMPLES)))  # windows of ≥ 10 samples
        edges = np.searchsorted(t[a:b], np.linspace(t[a], t[b - 1], parts + 1)[1:-1]) + a
        bounds = np.r_[a, edges, b]
        out += [(int(i), int(j) - 1) for i, j in zip(bounds[:-1], bounds[1:]) if j - i >= 2]
    return out


def batch(logs, windows, sample_time, max_delay_s):
    """The :class:`Batch` of the ``windows`` (``[(log index, first, last)]``) of ``logs``;
    ``sample_time`` (s) spaces the warm-up, ``max_delay_s`` how far back commands are kept."""
    warm = int(np.ceil(WARMUP / sample_time))
    rows = []
    for i, a, b in windows:
        log = logs[i]
        t, t_cmd = np.asarray(log.t, float), np.asarray(command_times(log), float)
        history = t[a] > t_cmd[0]  # commands before the window: run the actuator over them
        k = warm if history else 0
        times = np.r_[t[a] - sample_time * np.arange(k, 0, -1), t[a : b + 1]]
        lo = max(int(np.searchsorted(t_cmd, times[0] - max_delay_s, side="right")) - 1, 0)
        hi = max(int(np.searchsorted(t_cmd, t[b], side="right")), lo + 1)
        rows.append((i, a, b, k, times, t_cmd[lo:hi], np.asarray(log.u, float)[lo:hi]))
    n = max(len(r[4]) for r in rows)
    c = max(len(r[5]) for r in rows)
    shape = (len(rows), n)
    q, t, mask = np.zeros((*shape, 3)), np.zeros(shape), np.zeros(shape)
    frozen, index = np.zeros((len(rows), n - 1), bool), np.full(shape, -1)
    t_cmd, u_cmd = np.zeros((len(rows), c)), np.zeros((len(rows), c, 2))
    for w, (i, a, b, k, times, tc, uc) in enumerate(rows):
        m = len(times)
        poses = np.asarray(logs[i].q, float)[a : b + 1]
        q[w] = np.r_[np.repeat(poses[:1], k, 0), poses, np.repeat(poses[-1:], n - m, 0)]
        t[w] = np.r_[times, np.full(n - m, times[-1])]
        mask[w, k:m] = 1.0
        frozen[w, :k] = True
        index[w, k:m] = np.arange(a, b + 1)
        t_cmd[w] = np.r_[tc, tc[-1] + np.arange(1, c - len(tc) + 1)]
        u_cmd[w] = np.r_[uc, np.repeat(uc[-1:], c - len(tc), 0)]
    return Batch(
        *(jnp.asarray(x) for x in (q, t, mask, frozen, t_cmd, u_cmd)),
        np.asarray([r[0] for r in rows]),
        index,
    )


def per_log(values, data, logs):
    """Per-window sample values (W, n, ...) back on each log's samples: a list of
    (len(log.t), ...) arrays, NaN where no window fitted the sample (a jump, a short
    piece)."""
    values = np.asarray(values)
    out = [np.full((len(log.t), *values.shape[2:]), np.nan) for log in logs]
    for w, i in enumerate(data.log):
        keep = data.index[w] >= 0
        out[i][data.index[w][keep]] = values[w][keep]
    return out
