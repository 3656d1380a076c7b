"""The study engine: a set-up, a scenario distribution and gains → per-scenario metrics, on
one device or sharded across many.

Scenario ``i`` is drawn from ``fold_in(key(seed), i)`` (:mod:`diffwmr.scenarios`), simulated
and reduced to :class:`~diffwmr.metrics.ScenarioMetrics` on the device; only those scalars
come back. Studies run in chunks of ``chunk_size`` scenarios (constant device memory), the
next chunk dispatched while the last is copied back. The host keeps 8 numbers per scenario:
in memory, or — a study given a ``store`` directory — in anonymous files there, written and
read in blocks (:mod:`diffwmr.mapped`), so that its memory does not grow with ``n``.
Every chunk is sharded along the scenario axis over a 1-D :class:`jax.sharding.Mesh` of all
devices (``NamedSharding(mesh, P("scenarios"))``), so the same call uses one CPU, eight GPUs,
or several hosts. Results do not depend on the chunk size or on the number of devices.

(An example of use is in :mod:`diffwmr.montecarlo`.)

Several processes (one per host, each seeing its local devices): start every process with
the same arguments and join them first — ``diffwmr montecarlo --coordinator HOST:PORT
--num-processes N --process-id I`` or :func:`diffwmr.distributed.initialize` (which wraps
``jax.distributed.initialize``, gloo collectives on CPU). Then ``jax.devices()`` lists the
devices of every process, :func:`run` builds its mesh over all of them, each process
computes its shard of every chunk, and the metrics are all-gathered, so every process returns
the same :class:`Result`; process 0 writes the files (the CLI does).

A study given a ``checkpoint`` directory saves every finished chunk there and, called again,
simulates only the chunks missing (:mod:`diffwmr.montecarlo.resume`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from diffwmr import mapped
from diffwmr._memo import memoised
from diffwmr.controllers.base import step_bytes
from diffwmr.metrics import METRICS, Criteria, RunningMetrics, ScenarioMetrics, column_dtype
from diffwmr.montecarlo import resume
from diffwmr.montecarlo.stats import failure_indices, paired_comparison, summarize
from diffwmr.scenarios import (
    ScenarioSpec,
    draw,
    scenario_sharding,
    setup_key,
    simulate_scenario,
    spreads,
)
from diffwmr.validation import check_disk, check_memory, check_option_int, gains_from


class Result(NamedTuple):
    """Per-scenario outcomes of a study, as NumPy arrays indexed by scenario.

    A study given a ``store`` returns read-only arrays mapped from anonymous files in that
    directory: they read as any array (indexing one pulls its pages into memory; the
    statistics of :mod:`diffwmr.montecarlo.stats` read them in blocks), and their disk space
    is freed when the last of them is dropped.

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
        return failure_indices(self.success)[0]

    def summary(self, confidence=0.95, alpha=0.95):
        """Statistics of the study as a JSON-ready dict (see
        :func:`diffwmr.montecarlo.stats.summarize`)."""
        return summarize(self, confidence, alpha)


def _study_fn(setup, rebuild, criteria, chunk, scenarios):
    """A jitted ``(gains, spreads, seed, start) -> ScenarioMetrics`` of scenarios ``start …
    +chunk``, sharded as ``scenarios``; ``rebuild(spreads)`` is the resolved scenario spec
    (:func:`diffwmr.scenarios.spreads`)."""
    # The metrics are reduced inside the rollout's scan: storing (steps, chunk) trajectories
    # and reducing them afterwards cost more than simulating them.
    accumulate = RunningMetrics(criteria)

    def chunk_fn(gains, spreads, seed, start):
        indices = jax.lax.with_sharding_constraint(start + jnp.arange(chunk), scenarios)
        spec = rebuild(spreads)
        batch = jax.vmap(lambda i: draw(spec, setup, seed, i))(indices)
        # a scenario may follow a perturbed reference: simulate_scenario measures against it
        run = lambda s: simulate_scenario(setup, gains, s, accumulate=accumulate).value
        return jax.vmap(run)(batch)

    # replicated outputs: every process of a multi-host run can read all of them
    return jax.jit(chunk_fn, out_shardings=NamedSharding(scenarios.mesh, P()))


def criteria_for(criteria, spec, setup):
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


MAX_SCENARIOS = 10**9  # scenario indices are 32-bit; a study beyond this is refused
MAX_CHUNK = 2**20
"""The most scenarios simulated at once (a few hundred MB of device memory; throughput is
flat long before it)."""


def _check_run_args(n, chunk_size, seed):
    check_option_int("n", n, 1, MAX_SCENARIOS)
    check_option_int("chunk_size", chunk_size, 1, MAX_CHUNK)
    check_option_int("seed", seed, 0, 2**32 - 1)


BYTES_PER_SCENARIO = 8 * len(METRICS) + 2  # the float64 metrics and two bool flags
CHUNK_FILE_BYTES = 4096  # a checkpoint chunk's zip and .npy headers and metadata
FIXED_BYTES = 4 * 2**20  # a study's summaries, comparison and two plots


def disk_need(n, n_chunks):
    """Bytes of disk one gain set of a study of ``n`` scenarios in ``n_chunks`` chunks takes
    (an upper estimate): its per-scenario results in the store and their checkpoint (each
    :data:`BYTES_PER_SCENARIO` a scenario, the chunks' headers), ``metrics.npz`` (the same
    and the int64 index), the summaries and plots."""
    results = n * BYTES_PER_SCENARIO
    return 2 * results + n_chunks * CHUNK_FILE_BYTES + results + 8 * n + FIXED_BYTES


class Study:
    """A study compiled once: ``Study(setup, spec, n, seed, criteria, chunk_size, devices,
    store=None)``, then ``study(gains, progress=False)`` → :class:`Result`, for as many gain
    sets as wanted without recompiling (arguments as in :func:`run`)."""

    def __init__(self, setup, spec, n, seed, criteria, chunk_size, devices, store=None):
        spec = ScenarioSpec() if spec is None else spec
        _check_run_args(n, chunk_size, seed)
        if store is None:  # (a store's free space is checked by each call)
            check_memory(f"a study of {n} scenarios", int(n) * BYTES_PER_SCENARIO)
        self.spreads, rebuild, structure = spreads(spec, setup)  # (checks the spec)
        self.setup, self.spec, self.n, self.seed = setup, spec, int(n), int(seed)
        self.store = store
        self.criteria = criteria_for(criteria, spec, setup)
        self.criteria.check(setup.steps * setup.dt)
        sharding = scenario_sharding(devices)
        n_dev = self.n_devices = sharding.mesh.devices.size
        # equal chunks (little padding in the last), each a multiple of the device count
        per_chunk = math.ceil(self.n / math.ceil(self.n / chunk_size))
        self.chunk = n_dev * math.ceil(per_chunk / n_dev)
        law = step_bytes(setup.controller, setup.gains, setup.q0, setup.reference)
        check_memory(f"a chunk of {self.chunk} scenarios of this law", self.chunk * law)
        # one program for equal set-ups and spec structures (diffwmr._memo): a sweep over
        # spreads, or a study of a set-up prepared again, traces and compiles nothing new
        self.fn = memoised(
            ("study", setup_key(setup), structure, self.criteria, self.chunk, sharding),
            lambda: _study_fn(setup, rebuild, self.criteria, self.chunk, sharding),
        )

    def gains(self, gains=None):
        """The law's gains from ``gains`` (its NamedTuple, a mapping of its fields as in
        ``result.json``, or ``None``: the set-up's), checked."""
        default = self.setup.gains
        gains = default if gains is None else gains_from(gains, default)
        if self.setup.controller.check is not None:
            self.setup.controller.check(gains)
        # one dtype and one placement for every gain set, so that they all share the
        # compiled study: gains a tuner returns are committed to its mesh, and a committed
        # argument compiles a program of its own
        dtype = jnp.result_type(float)
        return jax.tree_util.tree_map(
            lambda x: (
                jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.inexact) else x
            ),
            jax.device_get(gains),
        )

    def __call__(self, gains=None, progress=False, checkpoint=None, identity=None):
        """The :class:`Result` of the study with ``gains`` (default: the set-up's).

        Args:
            progress: show a tqdm bar (scenarios/s and the time left), on process 0.
            checkpoint: a directory to save every finished chunk in and to resume from: the
                chunks it holds are read back, the others simulated
                (:mod:`diffwmr.montecarlo.resume`); the result is bit for bit that of an
                uninterrupted study. A checkpoint of another study is refused (ValueError).
            identity: JSON-able data that tells this study apart where the set-up's text
                does not (the CLI gives the resolved config); part of the fingerprint.
        """
        from tqdm.auto import tqdm

        gains = self.gains(gains)
        out = self._columns()
        writer = None
        if checkpoint is None:
            done = np.zeros(-(-self.n // self.chunk), bool)
        else:
            digest = resume.fingerprint(self, gains, identity)
            saved = resume.Checkpoint(checkpoint, digest, self.n, self.chunk)
            done = resume.load_everywhere(saved, out)
            writer = saved if jax.process_index() == 0 else None
        sizes = [min(self.chunk, self.n - k * self.chunk) for k in range(done.size)]
        bar = tqdm(
            total=self.n,
            initial=sum(s for s, d in zip(sizes, done) if d),
            unit="scenario",
            unit_scale=True,
            disable=not progress or jax.process_index() != 0,
            desc="Monte Carlo",
        )
        tic = time.perf_counter()
        seed = jnp.asarray(self.seed, jnp.uint32)
        pending = None
        for index in [*np.flatnonzero(~done).tolist(), None]:
            launched = (
                None
                if index is None
                else (index, self.fn(gains, self.spreads, seed, index * self.chunk))
            )
            if pending is not None:
                k, metrics = pending
                values = {
                    f: np.asarray(v[: sizes[k]], out[f].dtype)
                    for f, v in zip(ScenarioMetrics._fields, jax.device_get(metrics))
                }
                for f, v in values.items():
                    mapped.put(out[f], k * self.chunk, v)
                if writer is not None:
                    writer.save(k, values)
                bar.update(sizes[k])
            pending = launched
        bar.close()
        if self.store is not None:
            out = {f: mapped.read_only(v) for f, v in out.items()}
        return Result(
            n_scenarios=self.n,
            seed=self.seed,
            metrics={f: out[f] for f in METRICS},
            success=out["success"],
            diverged=out["diverged"],
            criteria=self.criteria,
            seconds=time.perf_counter() - tic,
        )

    def _columns(self):
        """``{field: (n,) array}`` to fill: in memory (NaN, or False), or anonymous files in
        the store (created if missing; refused when its disk is too full)."""
        dtypes = {f: column_dtype(f) for f in ScenarioMetrics._fields}
        if self.store is not None:
            Path(self.store).mkdir(parents=True, exist_ok=True)
            check_disk(f"a study of {self.n} scenarios", self.n * BYTES_PER_SCENARIO, self.store)
            return {f: mapped.scratch(self.n, dtype, self.store) for f, dtype in dtypes.items()}
        return {
            f: np.full(self.n, np.nan if dtype is np.float64 else False, dtype)
            for f, dtype in dtypes.items()
        }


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
    checkpoint=None,
    store=None,
):
    """Run a Monte Carlo study of ``setup`` under the scenario distribution ``spec``.

    Args:
        setup: the nominal :class:`~diffwmr.Setup` (controller, plant, reference, horizon).
        spec: a :class:`~diffwmr.scenarios.ScenarioSpec` (default: no variation).
        n: number of scenarios.
        seed: the study's seed; scenario ``i`` depends only on ``(seed, i)``.
        gains: the controller's gains: its NamedTuple or a mapping of its fields (e.g. the
            ``"gains"`` of a tuning ``result.json``); default: the set-up's.
        criteria: :class:`~diffwmr.metrics.Criteria` of success and divergence (default:
            within 2 cm from 5 s on, diverged beyond 2 m); its ``u_max`` defaults to the
            saturation of the actuator in use. A settle time beyond the run is refused.
        chunk_size: scenarios per chunk (rounded up to a multiple of the device count); it
            bounds the device memory and does not change the results; the study runs in
            equal chunks of at most this size.
        devices: the devices to shard over (default: ``jax.devices()``, every host's).
        progress: show a tqdm progress bar.
        checkpoint: a directory to save every chunk in and resume from (see
            :meth:`Study.__call__`).
        store: a directory to keep the per-scenario results in, on disk, instead of memory
            (see :class:`Result`); a study of more than they fit needs it. Default: memory.
    Returns:
        :class:`Result`.
    """
    study = Study(setup, spec, n, seed, criteria, chunk_size, devices, store)
    return study(gains, progress, checkpoint)


def rollouts(setup, spec, indices, gains=None, seed=0):
    """Re-simulate the scenarios ``indices`` (k,) of a study: ``(Rollout, position errors)``
    batched over k — exactly the runs the study measured (:func:`diffwmr.scenarios.replay`)."""
    from diffwmr.scenarios import replay, sample_at

    spec = ScenarioSpec() if spec is None else spec
    gains = setup.gains if gains is None else gains_from(gains, setup.gains)
    return replay(setup, gains, sample_at(spec, setup, seed, indices))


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
    store=None,
):
    """Run both gain sets on the same ``n`` scenarios (e.g. book vs tuned) and compare them
    (arguments as in :func:`run`).

    Returns:
        ``(result_a, result_b, paired_comparison(result_a, result_b))``.
    """
    study = Study(setup, spec, n, seed, criteria, chunk_size, devices, store)
    a, b = study(gains_a, progress), study(gains_b, progress)
    return a, b, paired_comparison(a, b, confidence)
