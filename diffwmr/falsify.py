"""Falsification: the scenarios of a box of conditions where gains come closest to failing,
found by climbing the robustness margin with gradients through the simulator — as
falsification tools (S-TaLiRo, Breach) search a system's inputs for a violation of a
requirement with its quantitative robustness as the objective.

The box is a ``[scenarios]`` spec's (:class:`~diffwmr.scenarios.ScenarioSpec`): the start
within ``q0_box`` of the nominal one, each plant parameter's factor within ``1 ± h`` of
``mismatch``, each reference offset within ``± h`` of ``reference``, the delay an integer of
``delay = [lo, hi]`` (enumerated, not climbed), the actuator as given. The noise is off, or
fixed (each scenario's noise drawn from one of a few seeds, its ``noise_seed``, the spec's
σ's); a Gaussian start (``q0_std``) has no box and is refused.

Method (:func:`falsify`): a random sample (``sample_fraction`` of the budget); from its
worst points, at least 0.5 apart in the box's unit coordinates, ``restarts`` climbs, each at
the worst delay of its start (every delay simulated), by projected Adam on the smooth margin
(the running ``soft_margin`` of :mod:`diffwmr.running`; half the climbs on its position
terms alone, since the heading's saturates at π), each coordinate clipped to the box, the
step decaying linearly, the temperature lowered half-way; then every delay at each climb's
worst point. Every run evaluated is judged by the exact margin
(:func:`diffwmr.running.margin`), the worst kept.

It lives in ``diffwmr``, not ``diffwmr_tuning``: ``diffwmr montecarlo --replay`` and the
studies rebuild and re-simulate its scenarios, and ``diffwmr`` may not import the tuning
layer; so it is a small projected gradient search with restarts, without the tuning layer's
swarm. Rollouts are counted as they cost: a forward run counts 1, a gradient (the forward
pass and its reverse) :data:`GRADIENT_COST`.

Each scenario found is a record in the ``[scenarios]`` terms a user reads (:func:`record`);
:func:`build` makes the simulated scenario of a record, the one function the search, its
final evaluation and ``--replay`` (:func:`margins_of`) all go through, so the margins
reproduce bit for bit.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._memo import memoised, value_key
from diffwmr.actuators import Actuator, Delay
from diffwmr.metrics import Criteria, criteria_scales
from diffwmr.models import DiffDrive, WheelMismatch
from diffwmr.running import Running, margin
from diffwmr.scenarios import Scenario, resolve, setup_key, simulate_scenario
from diffwmr.simulate import Noise
from diffwmr.validation import check_needs, check_option_choice, check_option_int

GRADIENT_COST = 4
"""Rollouts a gradient counts as by default: its forward pass and the reverse pass (measured
at 2.8–3.7 forward runs of the same batch for Examples 3.8, 3.9 and 3.10 on CPU, the fastest
of 7 calls; rounded up). ``python -m experiments.falsify`` measures it for each law."""
CHUNK = 512  # scenarios per compiled evaluation: one program for every batch size
NOISES = ("off", "fixed")


class Box(NamedTuple):
    """The conditions' box (:func:`box`): ``start`` (3,) half-widths (m, m, rad),
    ``mismatch`` ``{parameter: h}``, ``reference`` ``{field: h}`` (absolute), ``delay``
    ``(lo, hi)`` or ``None``, the ``actuator`` (resolved, or ``None``: the set-up's) and the
    ``noise`` σ's of the fixed-noise scenarios (a :class:`~diffwmr.Noise`)."""

    start: Any
    mismatch: dict
    reference: dict
    delay: Any
    actuator: Any
    noise: Noise


def box(spec, setup):
    """The :class:`Box` of a :class:`~diffwmr.scenarios.ScenarioSpec` for ``setup``."""
    spec = resolve(spec, setup)
    no_gaussian = spec.q0_std is None or not np.any(spec.q0_std)
    check_needs("falsify", "a bounded start (q0_std = 0: a Gaussian start has no box)", no_gaussian)
    return Box(
        np.asarray(spec.q0_box if spec.q0_box is not None else np.zeros(3), float),
        {k: float(v) for k, v in (spec.mismatch or {}).items()},
        {k: float(v) for k, v in (spec.reference or {}).items()},
        spec.delay,
        spec.actuator,
        Noise(spec.measurement_std, spec.slip_std, spec.process_std),
    )


def _plant(nominal, factors):
    """The plant with each parameter scaled by its factor (``r``: the common radius, which
    scales each wheel's own too), as :mod:`diffwmr.scenario_fields` draws a mismatch."""
    if not factors:
        return nominal
    identified = isinstance(nominal, WheelMismatch)
    base = nominal.plant if identified else nominal
    fields = [f for f in base._fields if getattr(base, f) is not None]
    scale = {f: factors.get(f, 1.0) for f in fields}
    if "r" in factors:
        for f in ("r_right", "r_left"):
            if f in scale:
                scale[f] = scale[f] * factors["r"]
    dtype = jnp.result_type(float)
    model = base._replace(**{f: jnp.asarray(getattr(base, f), dtype) * scale[f] for f in fields})
    if identified:
        return WheelMismatch(nominal.nominal, model)
    return WheelMismatch(nominal, model) if isinstance(nominal, DiffDrive) else model


def build(setup, box_, fields, noise="off"):
    """The :class:`~diffwmr.scenarios.Scenario` of ``fields`` (arrays, may be traced):
    ``start_offset`` (3,), ``factors`` ``{parameter: factor}``, ``reference_offsets``
    ``{field: offset}``, ``delay`` (control steps) and ``noise_seed`` — the one function
    that makes a scenario of a record (:func:`fields_of`)."""
    dtype = jnp.result_type(float)
    q0 = jnp.asarray(setup.q0, dtype) + fields["start_offset"]
    reference = None
    if box_.reference:
        ref = setup.reference
        offsets = fields["reference_offsets"]
        reference = ref._replace(**{f: getattr(ref, f) + offsets[f] for f in box_.reference})
    actuator = None
    if box_.actuator is not None:
        given = box_.actuator
        actuator = Actuator(*(None if x is None else jnp.asarray(x, dtype) for x in given[:3]))
        actuator = actuator._replace(delay=given.delay)
    if box_.delay is not None:
        actuator = actuator or setup.options.get("actuator") or Actuator()
        actuator = actuator._replace(delay=Delay(fields["delay"], box_.delay[1]))
    noisy = noise == "fixed" and any(v is not None for v in box_.noise)
    chosen = Noise(*(None if v is None else jnp.asarray(v, dtype) for v in box_.noise))
    return Scenario(
        q0,
        _plant(setup.model, fields["factors"]),
        chosen if noisy else Noise(),
        jax.random.key(fields["noise_seed"]),
        reference,
        actuator,
    )


def _from_unit(box_, u, delay, seed):
    """The fields of the point ``u`` ∈ [−1, 1]^D of the box (start, factors, offsets)."""
    n, m = 3, len(box_.mismatch)
    start = jnp.asarray(box_.start, u.dtype) * u[:n]
    factors = {p: 1.0 + h * u[n + i] for i, (p, h) in enumerate(box_.mismatch.items())}
    offsets = {f: h * u[n + m + i] for i, (f, h) in enumerate(box_.reference.items())}
    return {"start_offset": start, "factors": factors, "reference_offsets": offsets,
            "delay": delay, "noise_seed": seed}  # fmt: skip


def dimension(box_):
    """The number of continuous coordinates of the box."""
    return 3 + len(box_.mismatch) + len(box_.reference)


def record(setup, box_, u, delay, seed, noise):
    """The record of a point of the box, in ``[scenarios]`` terms (plain Python numbers):
    ``start_offset`` and ``start`` (m, m, rad), ``factors`` of the plant's parameters,
    ``reference_offsets``, ``delay`` (steps; ``None`` without a delay range) and
    ``noise_seed`` (``None`` with the noise off)."""
    fields = jax.tree_util.tree_map(np.asarray, _from_unit(box_, jnp.asarray(u), delay, seed))
    offset = [float(x) for x in fields["start_offset"]]
    return {
        "start_offset": offset,
        "start": [float(a) + b for a, b in zip(np.asarray(setup.q0, float), offset)],
        "factors": {p: float(f) for p, f in fields["factors"].items()},
        "reference_offsets": {f: float(o) for f, o in fields["reference_offsets"].items()},
        "delay": None if box_.delay is None else int(delay),
        "noise_seed": int(seed) if noise == "fixed" else None,
    }


def fields_of(records, box_):
    """The batched fields of ``records`` (their printed numbers, exactly) for :func:`build`."""
    f64 = jnp.result_type(float)
    column = lambda get: jnp.asarray(np.array([get(r) for r in records]), f64)
    return {
        "start_offset": column(lambda r: r["start_offset"]),
        "factors": {p: column(lambda r, p=p: r["factors"][p]) for p in box_.mismatch},
        "reference_offsets": {
            f: column(lambda r, f=f: r["reference_offsets"][f]) for f in box_.reference
        },
        "delay": jnp.asarray([r["delay"] or 0 for r in records], jnp.int32),
        "noise_seed": jnp.asarray([r["noise_seed"] or 0 for r in records], jnp.int32),
    }


def _accumulator(criteria, temperature=None, position_only=False):
    """The running totals of the exact margin, and of the soft one at ``temperature`` (of the
    position and bound terms alone if ``position_only``)."""
    fields = ("late_error", "late_heading", "max_error", "start_error", "finite")
    if temperature is None:
        return Running(None, fields, float(criteria.settle_time))
    tolerance, heading, bound = criteria_scales(criteria)
    scales = (tolerance, None if position_only else heading, bound, float(temperature))
    return Running(None, fields + ("soft_margin",), float(criteria.settle_time), scales)


def judge(setup, box_, criteria, temperature, noise, gains, fields, position_only=False):
    """``(soft margin or None, (exact margin, late error))`` of one scenario's fields (the
    soft one of the position and bound terms alone if ``position_only``)."""
    scenario = build(setup, box_, fields, noise)
    accumulate = _accumulator(criteria, temperature, position_only)
    totals = simulate_scenario(setup, gains, scenario, accumulate=accumulate).value
    exact = margin(totals.late_error, totals.late_heading, totals.max_error, totals.finite,
                   *criteria_scales(criteria), start_error=totals.start_error)  # fmt: skip
    return totals.soft_margin, (exact, totals.late_error)


def _program(setup, box_, criteria, noise, temperature=None, position_only=False):
    """The jitted ``forward(gains, fields) -> (exact margins, late errors)`` (``temperature``
    ``None``), or ``gradient(gains, u, delay, seed)`` of the soft margin at ``temperature``."""
    settings = (box_, criteria, noise, temperature, position_only)
    key = ("falsify", setup_key(setup), value_key(settings))

    def make():
        judge_ = lambda g, f: judge(setup, box_, criteria, temperature, noise, g, f, position_only)
        if temperature is None:
            return jax.jit(jax.vmap(lambda g, f: judge_(g, f)[1], (None, 0)))
        at = lambda g, u, d, s: judge_(g, _from_unit(box_, u, d, s))
        return jax.jit(jax.vmap(jax.value_and_grad(at, 1, has_aux=True), (None, 0, 0, 0)))

    return memoised(key, make)


def _forward(forward, gains, fields, n):
    """Exact margins and late errors (NumPy) of ``n`` batched fields, in chunks of
    :data:`CHUNK` (the last padded: one program whatever ``n``)."""
    margins, late = [], []
    for start in range(0, n, CHUNK):
        stop = min(start + CHUNK, n)
        part = jax.tree_util.tree_map(lambda x: x[start:stop], fields)
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], CHUNK - (stop - start), 0)])
        m, e = forward(gains, jax.tree_util.tree_map(pad, part))
        margins.append(np.asarray(m)[: stop - start])
        late.append(np.asarray(e)[: stop - start])
    return np.concatenate(margins), np.concatenate(late)


def margins_of(setup, gains, spec, criteria, records, noise="off"):
    """``(exact margins, late errors)`` of ``records`` (:func:`record`) re-simulated: what
    :func:`falsify` reports and ``diffwmr montecarlo --replay`` checks, bit for bit."""
    box_ = box(spec, setup)
    forward = _program(setup, box_, criteria or Criteria(), noise)
    return _forward(forward, gains, fields_of(records, box_), len(records))


class Found(NamedTuple):
    """What :func:`falsify` found: ``records`` worst first, distinct (each with its ``margin``,
    ``late_error`` (m) and ``success``), ``rollouts`` used (as counted: module docstring),
    ``sample_worst`` (the worst exact margin of the random sample, of ``sample_size``),
    ``first_failure`` (rollouts counted when a negative margin was first seen, ``None``: no
    failure found) and the ``delays`` enumerated (``None``: no delay range)."""

    records: list
    rollouts: int
    sample_worst: float
    sample_size: int
    first_failure: int | None
    delays: list | None


def falsify(setup, gains, spec, criteria=None, budget=10_000, restarts=16, noise="off",
            noise_seeds=8, seed=0, temperatures=(0.3, 0.02), sample_fraction=0.25,
            learning_rate=0.2, gradient_cost=GRADIENT_COST):  # fmt: skip
    """The worst scenarios of ``spec``'s box for ``gains`` (module docstring).

    Args:
        setup: the nominal :class:`~diffwmr.Setup`; gains: its controller's gains.
        spec: a :class:`~diffwmr.scenarios.ScenarioSpec` (its box: :func:`box`).
        criteria: :class:`~diffwmr.metrics.Criteria` (default ``Criteria()``).
        budget: rollouts to spend, at least ``restarts × (delays + 1 + GRADIENT_COST) +
            restarts`` (counted exactly; the count is ``Found.rollouts``, never above it).
        restarts: climbs, from the worst points of the sample.
        noise: ``"off"`` or ``"fixed"`` (each scenario's noise from one of ``noise_seeds``
            seeds: a random choice, kept while climbing).
        seed: the sample's seed. temperatures: the soft-min's ``T`` (normalised margin) of
            the climb's first half (large: the gradient of every term, which finds the
            transients), and of its second (small: the smallest term's).
        sample_fraction: the budget's share of the random sample. learning_rate: Adam's
            first step in the box's unit coordinates (decays linearly to a tenth).
        gradient_cost: the rollouts one gradient counts as (what it costs, in forward runs).
    Returns:
        :class:`Found`; its records are the distinct points the restarts found, worst first.
    """
    criteria = Criteria() if criteria is None else criteria
    check_option_choice("noise", noise, NOISES)
    restarts = check_option_int("restarts", restarts, 1)
    box_ = box(spec, setup)
    delays = [0] if box_.delay is None else list(range(box_.delay[0], box_.delay[1] + 1))
    fixed = restarts * (2 * len(delays) + 1)  # the delays twice and the final evaluation
    gradient_cost = check_option_int("gradient_cost", gradient_cost, 1)
    budget = check_option_int("budget", budget, fixed + restarts * (1 + gradient_cost))
    forward = _program(setup, box_, criteria, noise)
    # the margin is the least of its terms, so its worst is the least of each term's worst:
    # the odd restarts climb the position terms alone (the heading's saturates at π, where
    # its gradient vanishes), the even ones the whole margin
    groups = [np.arange(restarts) % 2 == 0, np.arange(restarts) % 2 == 1]
    alone = [False, criteria.judges_heading]
    gradients = [
        [_program(setup, box_, criteria, noise, t, a) for a in alone] for t in temperatures
    ]
    rng = np.random.default_rng(seed)
    n_sample = max(restarts, int(budget * sample_fraction))
    steps = (budget - fixed - n_sample) // (gradient_cost * restarts)
    u = rng.uniform(-1.0, 1.0, (n_sample, dimension(box_)))
    d = rng.choice(delays, n_sample)
    s = rng.integers(0, noise_seeds, n_sample) if noise == "fixed" else np.zeros(n_sample, int)
    m, late = _forward(forward, gains, _batch(box_, u, d, s), n_sample)
    seen = _Seen(first=int(np.argmax(m < 0)) + 1 if np.any(m < 0) else None, used=n_sample)
    tolerance = criteria.tolerance
    position = np.where(np.isfinite(late), (tolerance - late) / tolerance, -np.inf)
    chosen = np.zeros(restarts, int)  # each group from the worst of the sample by its terms
    chosen[groups[0]] = _diverse(u, m, int(groups[0].sum()))
    chosen[groups[1]] = _diverse(u, position if alone[1] else m, int(groups[1].sum()))
    best_u, s = u[chosen], s[chosen]
    d, best_m = _worst_delay(
        forward, gains, box_, best_u, s, delays, seen, criteria.tolerance, groups[1] & alone[1]
    )
    x, mean, var = jnp.asarray(best_u), jnp.zeros_like(best_u), jnp.zeros_like(best_u)
    for k in range(steps):
        programs = gradients[k * len(gradients) // max(steps, 1)]
        exact, g = np.zeros(restarts), np.zeros(x.shape)
        for group, gradient in zip(groups, programs):
            if group.any():
                args = (x[group], jnp.asarray(d[group]), jnp.asarray(s[group]))
                (_, (exact[group], _)), g[group] = gradient(gains, *args)
        seen.count(gradient_cost * restarts, exact)
        better = exact < best_m
        best_u[better], best_m[better] = np.asarray(x)[better], exact[better]
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        mean, var = 0.9 * mean + 0.1 * g, 0.999 * var + 0.001 * g * g
        rate = learning_rate * (1.0 - 0.9 * k / max(steps - 1, 1))
        step = (mean / (1 - 0.9 ** (k + 1))) / (jnp.sqrt(var / (1 - 0.999 ** (k + 1))) + 1e-8)
        x = jnp.clip(x - rate * step, -1.0, 1.0)  # descent on the margin, projected on the box
    d, _ = _worst_delay(forward, gains, box_, best_u, s, delays, seen)
    d = d if box_.delay is not None else np.zeros(restarts, int)
    records = [record(setup, box_, best_u[i], d[i], s[i], noise) for i in range(restarts)]
    margins, late = _forward(forward, gains, fields_of(records, box_), restarts)
    seen.count(restarts, margins)
    for r, mi, ei in zip(records, margins, late):
        r.update(margin=float(mi), late_error=float(ei), success=bool(mi >= 0))
    order = sorted(range(restarts), key=lambda i: (records[i]["margin"], i))
    shown = None if box_.delay is None else delays
    worst_first, kept = [], []
    for i in order:  # restarts that met at one point listed once (the worst of them)
        if not any(_same_point(best_u[i], best_u[j], d[i], d[j], s[i], s[j]) for j in kept):
            kept.append(i)
            worst_first.append(records[i])
    return Found(worst_first, seen.used, float(np.min(m)), n_sample, seen.first, shown)


SAME_POINT = 1e-2
"""Two points of the box closer than this in every unit coordinate (its width is 1: 1 % of
each range), of one delay and noise seed, are one scenario: restarts that climbed into one
basin (3.10's small box: three restarts 1.3e-3 apart in the radius factor, margins equal to
4e-6)."""


def _same_point(u, v, delay_u, delay_v, seed_u, seed_v):
    close = np.max(np.abs(np.asarray(u) - np.asarray(v)), initial=0.0) < SAME_POINT
    return bool(close and delay_u == delay_v and seed_u == seed_v)


class _Seen:
    """The rollouts counted so far, and when a failure was first seen."""

    def __init__(self, first, used):
        self.first, self.used = first, used

    def count(self, cost, margins):
        self.used += cost
        if self.first is None and np.any(np.asarray(margins) < 0):
            self.first = self.used


def _batch(box_, u, d, s):
    return jax.vmap(lambda u, d, s: _from_unit(box_, u, d, s))(jnp.asarray(u), d, s)


def _diverse(u, margins, k, spread=0.5):
    """Indices of ``k`` of the lowest ``margins`` whose points ``u`` lie at least ``spread``
    apart (sup norm, unit coordinates), worst first; the next worst if too few are."""
    order = np.argsort(margins, kind="stable")
    chosen = []
    for i in order:
        if all(np.max(np.abs(u[i] - u[j])) >= spread for j in chosen):
            chosen.append(i)
            if len(chosen) == k:
                return np.array(chosen)
    rest = [i for i in order if i not in chosen]
    return np.array(chosen + rest[: k - len(chosen)])


def _worst_delay(forward, gains, box_, u, s, delays, seen, tolerance=None, by_position=None):
    """``(delays, margins)``: the worst delay of ``delays`` at each point ``u`` (every one
    simulated) and its margin; the points ``by_position`` (a mask) ranked by their position
    margin ``(tolerance − late error) / tolerance`` instead."""
    n = len(u)
    grid = _batch(box_, np.repeat(u, len(delays), 0), np.tile(delays, n), np.repeat(s, len(delays)))
    margins, late = (x.reshape(n, -1) for x in _forward(forward, gains, grid, n * len(delays)))
    seen.count(n * len(delays), margins)
    rank = margins
    if by_position is not None:
        position = np.where(np.isfinite(late), (tolerance - late) / tolerance, -np.inf)
        rank = np.where(by_position[:, None], position, margins)
    worst = rank.argmin(1)
    return np.asarray(delays)[worst], margins[np.arange(n), worst]


def random_records(setup, spec, n, seed=0, noise="off", noise_seeds=8):
    """``n`` records of points drawn uniformly in ``spec``'s box (delays uniform among the
    integers of its range), e.g. a tuner's training scenarios."""
    box_ = box(spec, setup)
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, (n, dimension(box_)))
    d = rng.integers(box_.delay[0], box_.delay[1] + 1, n) if box_.delay else np.zeros(n, int)
    s = rng.integers(0, noise_seeds, n) if noise == "fixed" else np.zeros(n, int)
    return [record(setup, box_, u[i], d[i], s[i], noise) for i in range(n)]
