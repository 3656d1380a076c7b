"""Monte Carlo robustness studies: one call from a set-up, a scenario distribution and gains
to per-scenario metrics and their statistics — on one device, or sharded across many.

Scenario ``i`` is drawn from ``fold_in(key(seed), i)`` (:mod:`diffwmr.scenarios`), simulated
and reduced to :class:`~diffwmr.metrics.ScenarioMetrics` on the device; only those scalars
come back. Studies run in chunks of ``chunk_size`` scenarios (constant device memory; the
host keeps 8 numbers per scenario), the next chunk dispatched while the last is copied back.
Every chunk is sharded along the scenario axis over a 1-D :class:`jax.sharding.Mesh` of all
devices (``NamedSharding(mesh, P("scenarios"))``), so the same call uses one CPU, eight GPUs,
or several hosts. Results do not depend on the chunk size or on the number of devices.

Example:
    >>> from diffwmr import book, montecarlo
    >>> from diffwmr.scenarios import ScenarioSpec
    >>> spec = ScenarioSpec(q0_box=(0.1, 0.1, 0.3), measurement_std=(0.005, 0.005, 0.01))
    >>> result = montecarlo.run(book.example("3.9"), spec, n=10_000, seed=0)
    >>> result.summary()["success_rate"], result.failures[:5]

Several hosts (one process per host, each seeing its local accelerators): start every
process with the same script and arguments, and before anything else call::

    jax.distributed.initialize(coordinator_address="host0:1234",
                               num_processes=N, process_id=RANK)

(on SLURM or Cloud TPU ``jax.distributed.initialize()`` finds these by itself). Then
``jax.devices()`` lists the devices of every host, :func:`run` builds its mesh over all of
them, each host computes its shard of every chunk, and the metrics are all-gathered, so every
process returns the same :class:`Result`; write files from ``jax.process_index() == 0`` only
(the CLI does).
"""

from __future__ import annotations

import inspect
import json
import math
import numbers
import statistics
import time
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from diffwmr.actuators import Actuator
from diffwmr.metrics import Criteria, RunningMetrics, ScenarioMetrics, errors
from diffwmr.scenarios import (
    ScenarioSpec,
    check,
    sample_one,
    scenario_sharding,
    simulate_scenario,
)

METRICS = tuple(f for f in ScenarioMetrics._fields if f not in ("success", "diverged"))
"""The continuous per-scenario metrics that summaries describe."""


class Result(NamedTuple):
    """Per-scenario outcomes of a study, as NumPy arrays indexed by scenario.

    Attributes:
        n_scenarios: number of scenarios ``n``.
        seed: the study's seed.
        metrics: ``{name: (n,) array}`` for every name in :data:`METRICS`.
        success: (n,) bool.
        diverged: (n,) bool (always a failure).
        criteria: the :class:`~diffwmr.metrics.Criteria` applied.
        seconds: wall time of the study (s).
    """

    n_scenarios: int
    seed: int
    metrics: dict
    success: np.ndarray
    diverged: np.ndarray
    criteria: Criteria
    seconds: float

    @property
    def failures(self):
        """Indices of every failed scenario (diverged ones included), ascending."""
        return np.flatnonzero(~self.success)

    def summary(self, confidence=0.95, alpha=0.95):
        """Statistics of the study as a JSON-ready dict (see :func:`summarize`)."""
        return summarize(self, confidence, alpha)


def _study_fn(setup, spec, criteria, chunk, scenarios):
    """A jitted ``(gains, seed, start) -> ScenarioMetrics`` of scenarios ``start … +chunk``,
    sharded as ``scenarios``."""
    # The metrics are reduced inside the rollout's scan: storing (steps, chunk) trajectories
    # and reducing them afterwards cost more than simulating them.
    accumulate = RunningMetrics(criteria)

    def chunk_fn(gains, seed, start):
        indices = jax.lax.with_sharding_constraint(start + jnp.arange(chunk), scenarios)
        batch = jax.vmap(lambda i: sample_one(spec, setup, seed, i))(indices)
        # a scenario may follow a perturbed reference: simulate_scenario measures against it
        run = lambda s: simulate_scenario(setup, gains, s, accumulate=accumulate).value
        return jax.vmap(run)(batch)

    # replicated outputs: every process of a multi-host run can read all of them
    return jax.jit(chunk_fn, out_shardings=NamedSharding(scenarios.mesh, P()))


def _criteria_for(criteria, spec, setup):
    """``criteria`` with ``u_max`` taken from the actuator in use when not given, as a tuple
    (the criteria are static, hence hashable, in the compiled study)."""
    criteria = Criteria() if criteria is None else criteria
    u_max = criteria.u_max
    if u_max is None:
        actuator = spec.actuator or setup.options.get("actuator")
        u_max = None if actuator is None else actuator.u_max
    if u_max is not None:
        criteria = criteria._replace(u_max=tuple(np.ravel(np.asarray(u_max, float)).tolist()))
    return criteria


def _check_run_args(n, chunk_size, seed):
    for name, value, low in (("n", n, 1), ("chunk_size", chunk_size, 1), ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"{name} must be an integer ≥ {low}, got {value!r}")
    if seed >= 2**32:
        raise ValueError(f"seed must be < 2**32, got {seed!r}")


class Study:
    """A study compiled once: ``Study(setup, spec, n, seed, criteria, chunk_size, devices)``,
    then ``study(gains, progress=False)`` → :class:`Result`, for as many gain sets as wanted
    without recompiling (arguments as in :func:`run`)."""

    def __init__(self, setup, spec, n, seed, criteria, chunk_size, devices):
        spec = ScenarioSpec() if spec is None else spec
        _check_run_args(n, chunk_size, seed)
        check(spec, setup)
        self.setup, self.n, self.seed = setup, int(n), int(seed)
        self.criteria = _criteria_for(criteria, spec, setup)
        sharding = scenario_sharding(devices)
        n_dev = sharding.mesh.devices.size
        # equal chunks (little padding in the last), each a multiple of the device count
        per_chunk = math.ceil(self.n / math.ceil(self.n / chunk_size))
        self.chunk = n_dev * math.ceil(per_chunk / n_dev)
        self.fn = _study_fn(setup, spec, self.criteria, self.chunk, sharding)

    def __call__(self, gains=None, progress=False):
        from tqdm.auto import tqdm

        gains = self.setup.gains if gains is None else gains
        if self.setup.controller.check is not None:
            self.setup.controller.check(gains)
        out = {f: np.empty(self.n) for f in METRICS}
        out["success"] = np.empty(self.n, bool)
        out["diverged"] = np.empty(self.n, bool)
        starts = range(0, self.n, self.chunk)
        bar = tqdm(
            total=self.n,
            unit="scenario",
            disable=not progress or jax.process_index() != 0,
            desc="Monte Carlo",
        )
        tic = time.perf_counter()
        seed = jnp.asarray(self.seed, jnp.uint32)
        pending = None
        for start in [*starts, None]:
            launched = None if start is None else (start, self.fn(gains, seed, start))
            if pending is not None:
                first, metrics = pending
                count = min(self.chunk, self.n - first)
                for f, values in zip(ScenarioMetrics._fields, jax.device_get(metrics)):
                    out[f][first : first + count] = values[:count]
                bar.update(count)
            pending = launched
        bar.close()
        return Result(
            n_scenarios=self.n,
            seed=self.seed,
            metrics={f: out[f] for f in METRICS},
            success=out["success"],
            diverged=out["diverged"],
            criteria=self.criteria,
            seconds=time.perf_counter() - tic,
        )


def run(
    setup,
    spec=None,
    *,
    n,
    seed=0,
    gains=None,
    criteria=None,
    chunk_size=8192,
    devices=None,
    progress=False,
):
    """Run a Monte Carlo study of ``setup`` under the scenario distribution ``spec``.

    Args:
        setup: the nominal :class:`~diffwmr.Setup` (controller, plant, reference, horizon).
        spec: a :class:`~diffwmr.scenarios.ScenarioSpec` (default: no variation).
        n: number of scenarios.
        seed: the study's seed; scenario ``i`` depends only on ``(seed, i)``.
        gains: the controller's gains (default: the set-up's).
        criteria: :class:`~diffwmr.metrics.Criteria` of success and divergence; its
            ``u_max`` defaults to the saturation of the actuator in use.
        chunk_size: scenarios per chunk (rounded up to a multiple of the device count); it
            bounds the device memory and does not change the results; the study runs in
            equal chunks of at most this size.
        devices: the devices to shard over (default: ``jax.devices()``, every host's).
        progress: show a tqdm progress bar.
    Returns:
        :class:`Result`.
    """
    return Study(setup, spec, n, seed, criteria, chunk_size, devices)(gains, progress)


# --- statistics -----------------------------------------------------------------------------


def _z(confidence):
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson(successes, n, confidence=0.95):
    """Wilson score interval ``(lo, hi)`` of a binomial proportion ``successes / n``.

    ``(p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)`` with ``z`` the normal quantile.
    """
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n!r}")
    z = _z(confidence)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    return lo, 1.0 if successes == n else min(1.0, centre + half)


def cvar(values, alpha=0.95):
    """Conditional value at risk: the mean of the worst (largest) ``⌈(1−α) n⌉`` values."""
    values = np.sort(np.asarray(values, float))
    k = max(1, math.ceil((1 - alpha) * values.size - 1e-9))
    return float(values[-k:].mean())


def describe(values, alpha=0.95):
    """mean, std, p50/p95/p99, CVaR_α, min, max of the finite ``values``; non-finite ones
    (diverged runs, never-settled settling times) are counted in ``n_nonfinite``."""
    values = np.asarray(values, float)
    finite = values[np.isfinite(values)]
    stats = {"n_nonfinite": int(values.size - finite.size)}
    if finite.size == 0:
        return {k: None for k in ("mean", "std", "p50", "p95", "p99", "cvar", "min", "max")} | stats
    p50, p95, p99 = np.percentile(finite, [50, 95, 99])
    return {
        "mean": float(finite.mean()),
        "std": float(finite.std(ddof=1)) if finite.size > 1 else 0.0,
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "cvar": cvar(finite, alpha),
        "min": float(finite.min()),
        "max": float(finite.max()),
    } | stats


def summarize(result, confidence=0.95, alpha=0.95, max_indices=1000):
    """A study's summary (JSON-ready): counts, success rate with its Wilson interval, the
    first ``max_indices`` failure indices, and :func:`describe` of every metric."""
    n_success = int(result.success.sum())
    failures = result.failures
    return {
        "n_scenarios": result.n_scenarios,
        "seed": result.seed,
        "success_rate": n_success / result.n_scenarios,
        "success_ci": list(wilson(n_success, result.n_scenarios, confidence)),
        "confidence": confidence,
        "cvar_alpha": alpha,
        "n_failures": int(failures.size),
        "n_diverged": int(result.diverged.sum()),
        "failure_indices": failures[:max_indices].tolist(),
        "failure_indices_truncated": bool(failures.size > max_indices),
        "criteria": result.criteria._asdict(),
        "metrics": {f: describe(result.metrics[f], alpha) for f in METRICS},
    }


def _paired(diff, z):
    diff = np.asarray(diff, float)
    diff = diff[np.isfinite(diff)]
    if diff.size == 0:
        return {"mean": None, "ci": [None, None], "n_pairs": 0}
    mean = float(diff.mean())
    half = z * float(diff.std(ddof=1)) / math.sqrt(diff.size) if diff.size > 1 else math.inf
    return {"mean": mean, "ci": [mean - half, mean + half], "n_pairs": int(diff.size)}


def paired_comparison(a, b, confidence=0.95):
    """Compare two :class:`Result` s of the same scenarios (same set-up, spec, seed, n):
    per-scenario differences ``b − a`` with normal confidence intervals of their mean.

    Returns:
        dict with ``success`` (rates, difference, CI, discordant counts) and ``metrics``
        (metric → mean of a, of b, difference and CI over the scenarios finite in both).
    """
    if (a.n_scenarios, a.seed) != (b.n_scenarios, b.seed):
        raise ValueError("a paired comparison needs results of the same scenarios (n, seed)")
    z = _z(confidence)
    sa, sb = a.success.astype(float), b.success.astype(float)
    success = _paired(sb - sa, z) | {
        "rate_a": float(sa.mean()),
        "rate_b": float(sb.mean()),
        "only_a": int(np.sum(a.success & ~b.success)),
        "only_b": int(np.sum(b.success & ~a.success)),
    }
    metrics = {}
    for f in METRICS:
        both = np.isfinite(a.metrics[f]) & np.isfinite(b.metrics[f])
        metrics[f] = {
            "mean_a": float(a.metrics[f][both].mean()) if both.any() else None,
            "mean_b": float(b.metrics[f][both].mean()) if both.any() else None,
        } | _paired(b.metrics[f][both] - a.metrics[f][both], z)
    return {"confidence": confidence, "success": success, "metrics": metrics}


def compare(
    setup,
    spec,
    gains_a,
    gains_b,
    *,
    n,
    seed=0,
    criteria=None,
    chunk_size=8192,
    devices=None,
    progress=False,
    confidence=0.95,
):
    """Run both gain sets on the same ``n`` scenarios (e.g. book vs tuned) and compare them.

    Returns:
        ``(result_a, result_b, paired_comparison(result_a, result_b))``.
    """
    study = Study(setup, spec, n, seed, criteria, chunk_size, devices)
    a, b = study(gains_a, progress), study(gains_b, progress)
    return a, b, paired_comparison(a, b, confidence)


# --- trajectories and figures -----------------------------------------------------------------


def rollouts(setup, spec, indices, gains=None, seed=0):
    """Re-simulate the scenarios ``indices`` (k,) of a study: ``(Rollout, references)``
    batched over k — exactly the runs the study measured."""
    spec = ScenarioSpec() if spec is None else spec
    check(spec, setup)
    gains = setup.gains if gains is None else gains

    @jax.jit
    def many(indices):
        def one(index):
            scenario = sample_one(spec, setup, seed, index)
            rollout = simulate_scenario(setup, gains, scenario)
            reference = setup.reference if scenario.reference is None else scenario.reference
            return rollout, errors(rollout, reference).position

        return jax.vmap(one)(indices)

    return many(jnp.asarray(indices))


def plot_study(result, setup, spec, out_dir, gains=None, n_paths=200, n_envelope=1000):
    """Write ``fan.png`` (paths, error percentile envelopes, failures in red) and
    ``metrics.png`` (histogram and empirical CDF of every metric) into ``out_dir``.

    The envelopes use the first ``n_envelope`` scenarios, re-simulated (constant memory).
    """
    from diffwmr.plot import _pyplot, reference_path

    plt = _pyplot()
    out_dir = Path(out_dir)
    n_env = min(n_envelope, result.n_scenarios)
    failed = result.failures[:30]
    indices = np.concatenate([np.arange(n_env), failed])
    rollout, err = jax.device_get(rollouts(setup, spec, indices, gains, result.seed))
    t = np.asarray(rollout.t)[0]
    q, err = np.asarray(rollout.q), np.asarray(err)
    is_fail = ~result.success[indices]
    shown = n_env + np.arange(failed.size)  # the failures drawn in red, at most 30

    fig, (ax_xy, ax_e) = plt.subplots(1, 2, figsize=(13, 5))
    for i in np.flatnonzero(~is_fail[:n_paths]):
        ax_xy.plot(q[i, :, 0], q[i, :, 1], color="C0", alpha=0.15, lw=0.7)
    for i in shown:
        ax_xy.plot(q[i, :, 0], q[i, :, 1], color="C3", alpha=0.6, lw=0.9)
    ref_xy = reference_path(setup.reference, t)
    ax_xy.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1.2, label="nominal reference")
    ax_xy.plot([], [], color="C0", label="runs")
    ax_xy.plot(
        [],
        [],
        color="C3",
        label=f"failures ({failed.size} of {result.failures.size} shown; n = {result.n_scenarios})",
    )
    ax_xy.set(xlabel="x [m]", ylabel="y [m]", title="paths", aspect="equal")
    ax_xy.legend(loc="best", fontsize=8)
    finite = np.where(np.isfinite(err[:n_env]), err[:n_env], np.nan)
    bands = np.nanpercentile(finite, [1, 5, 25, 50, 75, 95, 99], axis=0)
    ax_e.fill_between(t, bands[0], bands[6], color="C0", alpha=0.15, label="p1–p99")
    ax_e.fill_between(t, bands[1], bands[5], color="C0", alpha=0.25, label="p5–p95")
    ax_e.fill_between(t, bands[2], bands[4], color="C0", alpha=0.4, label="p25–p75")
    ax_e.plot(t, bands[3], color="C0", lw=1.5, label="median")
    for i in shown:
        ax_e.plot(t, err[i], color="C3", alpha=0.5, lw=0.8)
    crit = result.criteria
    ax_e.axhline(crit.tolerance, color="k", ls=":", lw=1, label="tolerance")
    ax_e.axvline(crit.settle_time, color="k", ls="-.", lw=1, label="settle time")
    ax_e.set(
        xlabel="t [s]",
        ylabel="position error [m]",
        yscale="log",
        title=f"error envelopes (first {n_env} scenarios)",
    )
    ax_e.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "fan.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(METRICS), figsize=(3.2 * len(METRICS), 6))
    for j, f in enumerate(METRICS):
        values = result.metrics[f]
        values = values[np.isfinite(values)]
        axes[0, j].hist(values, bins=50, color="C0")
        axes[0, j].set_title(f, fontsize=9)
        axes[1, j].plot(
            np.sort(values),
            np.linspace(0, 1, values.size, endpoint=False) + 1 / max(values.size, 1),
        )
        axes[1, j].set(ylabel="CDF" if j == 0 else None, ylim=(0, 1))
    fig.tight_layout()
    fig.savefig(out_dir / "metrics.png", dpi=110)
    plt.close(fig)


# --- configuration: TOML files and presets ----------------------------------------------------


class StudyConfig(NamedTuple):
    """A study as read from a config: the set-up, its controller's registry name, the
    scenario spec, criteria, ``n``, ``seed`` and ``chunk_size``."""

    setup: Any
    controller_name: str
    spec: ScenarioSpec
    criteria: Criteria
    n: int
    seed: int
    chunk_size: int


def _number(x):
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _integer(x):
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _vector(n, ok=lambda v: True, what=""):
    def check(x):
        return isinstance(x, list) and len(x) == n and all(_number(v) and ok(v) for v in x)

    return check, f"{n} numbers{what}"


def _positive(x):
    return _number(x) and math.isfinite(x) and x > 0


_ACTUATOR = {
    "u_max": _vector(2, lambda v: v > 0, " > 0"),
    "rate_max": _vector(2, lambda v: v > 0, " > 0"),
    "tau": _vector(2, lambda v: math.isfinite(v) and v >= 0, " ≥ 0, finite"),
}


def show_key(key):
    """A config key as an error message prints it: as written, or quoted when it holds
    characters that are not printable (so that the message stays one line)."""
    key = str(key)
    return key if key.isprintable() else repr(key)


def actuator_from_table(table, where="actuator"):
    """The :class:`~diffwmr.Actuator` of a config table ``{u_max, rate_max, tau}`` (each 2
    numbers); raises ValueError naming the key ``where.key`` and what it allows."""
    if not isinstance(table, dict):
        raise ValueError(f"config key {where} must be a table {{{', '.join(_ACTUATOR)}}}")
    for key, value in table.items():
        if key not in _ACTUATOR:
            raise ValueError(
                f"unknown config key {where}.{show_key(key)}; allowed: {sorted(_ACTUATOR)}"
            )
        ok, what = _ACTUATOR[key]
        if not ok(value):
            raise ValueError(f"config key {where}.{key} must be {what}, got {value!r}")
    return Actuator(**{k: tuple(float(x) for x in v) for k, v in table.items()})


def check_options(name, options, where="controller_options"):
    """Raise ValueError unless every key of ``options`` is an argument of controller
    ``name``'s factory (naming the unknown key ``where.key`` and the accepted ones)."""
    from diffwmr.controllers import REGISTRY

    accepted = inspect.signature(REGISTRY[name]).parameters
    unknown = sorted(set(options) - set(accepted), key=str)
    if unknown:
        raise ValueError(
            f"unknown config key {where}.{show_key(unknown[0])}; "
            f"{name} accepts: {', '.join(accepted) or 'nothing'}"
        )


def closed_loop_example(num, where="study.example"):
    """``book.example(num)`` when it is a closed-loop :class:`~diffwmr.Setup` (not a
    planning example); else ValueError naming ``where`` and the examples allowed."""
    from diffwmr import book

    setup = book.example(num)
    if not isinstance(setup, book.Setup):
        allowed = [k for k in book.EXAMPLES if isinstance(book.example(k), book.Setup)]
        raise ValueError(
            f"config key {where}: example {num} has no controller to simulate; one of {allowed}"
        )
    return setup


def _table_of_numbers(x):
    return isinstance(x, dict) and all(isinstance(k, str) and _number(v) for k, v in x.items())


SCHEMA = {
    "study": {
        "example": (lambda x: isinstance(x, str), 'a book example number, e.g. "3.9"'),
        "controller": (lambda x: isinstance(x, str), "a controller registry name"),
        "controller_options": (lambda x: isinstance(x, dict), "a table of factory options"),
        "n_scenarios": (lambda x: _integer(x) and x > 0, "an integer > 0"),
        "seed": (lambda x: _integer(x) and 0 <= x < 2**32, "an integer in [0, 2**32)"),
        "chunk_size": (lambda x: _integer(x) and x > 0, "an integer > 0"),
    },
    "scenarios": {
        "q0_box": _vector(3),
        "q0_std": _vector(3),
        "measurement_std": _vector(3),
        "slip_std": _vector(2),
        "process_std": _vector(3),
        "delay": (
            lambda x: isinstance(x, list) and len(x) == 2 and all(map(_integer, x)),
            "[lo, hi] integers (steps)",
        ),
        "mismatch": (
            lambda x: _number(x) or _table_of_numbers(x),
            "a number or a table {parameter = relative half-width}",
        ),
        "reference": (_table_of_numbers, "a table {reference field = half-width}"),
    },
    "actuator": _ACTUATOR,
    "criteria": {
        "tolerance": (_positive, "a number > 0 (m), finite"),
        "settle_time": (
            lambda x: _number(x) and math.isfinite(x) and x >= 0,
            "a number ≥ 0 (s), finite",
        ),
        "heading_tolerance": (_positive, "a number > 0 (rad), finite"),
        "bound": (_positive, "a number > 0 (m), finite"),
    },
}

PRESETS = {
    "quick": {
        "study": {"example": "3.9", "n_scenarios": 2000, "seed": 0},
        "scenarios": {
            "q0_box": [0.3, 0.3, 2.0],
            "measurement_std": [0.01, 0.01, 0.02],
            "slip_std": [0.05, 0.05],
            "mismatch": {"L": 0.1, "r": 0.05},
            "delay": [0, 6],
        },
        "actuator": {"u_max": [0.6, 6.0]},
        "criteria": {"tolerance": 0.02, "settle_time": 5.0, "bound": 2.0},
    },
}
PRESETS["default"] = {
    **PRESETS["quick"],
    "study": {**PRESETS["quick"]["study"], "n_scenarios": 100_000},
}


def validate_config(config):
    """Raise ValueError naming the first unknown key or wrongly typed value of ``config``."""
    if not isinstance(config, dict):
        raise ValueError("a Monte Carlo config must be a table")
    for section, entries in config.items():
        if section not in SCHEMA:
            raise ValueError(
                f"unknown config section [{show_key(section)}]; allowed: {sorted(SCHEMA)}"
            )
        if not isinstance(entries, dict):
            raise ValueError(f"config [{section}] must be a table")
        for key, value in entries.items():
            if key not in SCHEMA[section]:
                raise ValueError(
                    f"unknown config key {section}.{show_key(key)}; "
                    f"allowed: {sorted(SCHEMA[section])}"
                )
            ok, what = SCHEMA[section][key]
            if not ok(value):
                raise ValueError(f"config key {section}.{key} must be {what}, got {value!r}")


def load_config(path):
    """Read and validate a TOML study config (see :data:`SCHEMA`, :data:`PRESETS`)."""
    with open(path, "rb") as fh:
        try:
            config = tomllib.load(fh)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: not valid TOML: {err}") from None
    validate_config(config)
    return config


def controller_name(controller, dt=None):
    """The registry name of ``controller`` when it was built by ``make(name)`` with default
    options (or ``dt``), else ``None``."""
    from diffwmr.controllers import REGISTRY

    for name, factory in REGISTRY.items():
        for kwargs in ({}, {"dt": dt}):
            try:
                if factory(**kwargs).step is controller.step:
                    return name
            except (TypeError, ValueError):
                continue
    return None


def study_from_config(config):
    """Build a :class:`StudyConfig` from a validated config dict."""
    from diffwmr.controllers import REGISTRY, make

    validate_config(config)
    study = config.get("study", {})
    setup = closed_loop_example(study.get("example", "3.9"))
    name = study.get("controller")
    if name is not None:
        options = study.get("controller_options", {})
        if name in REGISTRY:  # else make names the registered controllers
            check_options(name, options, "study.controller_options")
        controller = make(name, **options)
        setup = setup._replace(controller=controller, gains=controller.default_gains)
    elif "controller_options" in study:
        raise ValueError("config key study.controller_options needs study.controller")
    else:
        name = controller_name(setup.controller, setup.dt)
    scen = dict(config.get("scenarios", {}))
    for key in ("q0_box", "q0_std", "measurement_std", "slip_std", "process_std", "delay"):
        if key in scen:
            scen[key] = tuple(scen[key])
    actuator = actuator_from_table(config["actuator"]) if "actuator" in config else None
    spec = ScenarioSpec(**scen, actuator=actuator)
    check(spec, setup)
    return StudyConfig(
        setup=setup,
        controller_name=name,
        spec=spec,
        criteria=Criteria(**config.get("criteria", {})),
        n=study.get("n_scenarios", 10_000),
        seed=study.get("seed", 0),
        chunk_size=study.get("chunk_size", 8192),
    )


def load_gains(path, study):
    """Gains from a tuning result ``{"controller": name, "gains": {field: value}}``; refuses
    another controller's result and unknown fields (missing fields keep the set-up's)."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from None
    if not isinstance(data, dict) or not isinstance(data.get("gains"), dict):
        raise ValueError(f'{path}: expected {{"controller": name, "gains": {{field: value}}}}')
    if data.get("controller") != study.controller_name:
        raise ValueError(
            f"{path} holds gains of controller {data.get('controller')!r}, but the study's "
            f"controller is {study.controller_name!r}"
        )
    defaults = study.setup.gains
    unknown = sorted(set(data["gains"]) - set(defaults._fields))
    if unknown:
        raise ValueError(
            f"{path}: unknown gains {unknown}; {study.controller_name} has {list(defaults._fields)}"
        )
    for field, value in data["gains"].items():
        if not _number(value):
            raise ValueError(f"{path}: gain {field} must be a number, got {value!r}")
    return defaults._replace(**{k: float(v) for k, v in data["gains"].items()})
