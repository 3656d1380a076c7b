"""A tuning run: a TOML config → a results directory, with checkpoints, resume and progress.

Config (every key optional; the defaults are the ``default`` preset)::

    seed = 0                            # scenarios, swarm and split are fixed by it
    controller = "linear_tracking"      # a name in diffwmr.controllers.REGISTRY
    example = "3.9"                     # the book's set-up: the nominal scenario, book gains
    pole_design = "none"                # feedback_linearization: "wn_zeta" or "locations"
    [controller_options]                # keyword arguments of the controller's factory
    [gains]                             # the free gains (or pole-design fields) and bounds;
    zeta = { lo = 0.1, hi = 10.0, scale = "log" }   # the other fields keep the book's values
    g = { lo = 1.0, hi = 1000.0, scale = "log" }
    [scenarios]                         # n_train, n_validation + ScenarioSpec fields:
    n_train = 1000                      # q0_box, q0_std, measurement_std, slip_std,
    n_validation = 500                  # mismatch, process_std, delay, actuator, reference
    q0_box = [0.3, 0.3, 0.6]
    [objective]                         # tuning.objectives.Objective: weights, aggregate
    ise_position = 1.0                  # ("mean", "cvar" at alpha, "worst"), bound,
    ise_heading = 0.01                  # divergence_cost, u_max and limit
    smoothness = 1e-6
    [tuner]
    method = "hybrid"                   # "pso", "gradient" or "hybrid" (swarm, then gradient)
    checkpoint_every = 10               # iterations (generations or steps); 0: phase ends only
    [tuner.pso]                         # particles, generations, chunk, inertia, cognitive,
    particles = 24                      # social, max_speed, boundary ("reflect" or "clip")
    generations = 20
    [tuner.gradient]                    # steps, learning_rate, clip_norm, chunk, patience
    steps = 100

An unknown key, a value of the wrong type, a non-finite number or a count out of its range is
a one-line ValueError naming the key and what it allows, raised before anything is traced
(:func:`resolve`, then :func:`prepare`). The results directory receives ``result.json``,
``convergence.png``, ``trajectories.png``, ``config.json`` (the resolved config) and
``checkpoint.npz``, each written atomically (temporary file, fsync, rename). A run resumed
from its checkpoint ends bit for bit where the uninterrupted run ends, even after a SIGKILL:
every chunk of iterations is a pure function of the state saved before it, and chunk
boundaries do not move. A checkpoint that cannot be read, or one of another config or
precision, is refused (ValueError), never silently restarted.
"""

from __future__ import annotations

import collections
import copy
import hashlib
import inspect
import io
import json
import math
import os
import time
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import scenarios
from diffwmr.controllers import REGISTRY, make
from diffwmr.montecarlo import actuator_from_table, check_options, closed_loop_example, show_key
from tuning import gradient, objectives, parametrize, pso

METHODS = ("pso", "gradient", "hybrid")
FORMAT = 1  # checkpoint format version

# Free gains when the config names none, per controller: explicit bounds, or a tuple of
# fields searched over a decade either side of the book's value on a log scale.
DEFAULT_FREE = {
    "linear_tracking": {
        "zeta": {"lo": 0.1, "hi": 10.0, "scale": "log"},
        "g": {"lo": 1.0, "hi": 1000.0, "scale": "log"},
    },
    "nonlinear_tracking": ("zeta", "g"),
    "periodic_tracking": ("zeta", "g"),
    "four_state_tracking": ("zeta", "g"),
    "feedback_linearization": ("k1", "k2", "k3", "k4"),
    "moving_point": ("K_v", "K_phi"),
    "reference_position": ("K1", "K2"),
    "intermediate_point": ("Kv", "Kw"),
    "intermediate_direction": ("Kv", "Kw"),
    "line_segments": ("K1", "K2"),
    "orientation": ("K",),
    "orientation_pi": ("K1", "K2"),
    "forward_motion": ("K",),
}


class _Leaf(NamedTuple):
    kind: str  # int | float | str | vector | table | number_or_table | any
    default: Any
    choices: tuple = ()
    length: int | None = None
    allowed: tuple = ()  # (predicate, what it allows) for an int or float


def _at_least(low):
    return (lambda v: v >= low, f">= {low}")


_SEED = (lambda v: 0 <= v < 2**32, "in [0, 2**32)")


def _objective_schema():
    kinds = {"u_max": _Leaf("vector", None, length=2), "aggregate": _Leaf("str", "mean")}
    defaults = objectives.Objective()._replace(ise_heading=0.01, smoothness=1e-6)
    schema = {}
    for name in objectives.Objective._fields:
        schema[name] = kinds.get(name, _Leaf("float", getattr(defaults, name)))
    schema["aggregate"] = _Leaf("str", "mean", objectives.AGGREGATES)
    return schema


_SCENARIO_KINDS = {
    "q0_box": _Leaf("vector", [0.3, 0.3, 0.6], length=3),
    "q0_std": _Leaf("vector", None, length=3),
    "measurement_std": _Leaf("vector", None, length=3),
    "slip_std": _Leaf("vector", None, length=2),
    "process_std": _Leaf("vector", None, length=3),
    "mismatch": _Leaf("number_or_table", None),
    "delay": _Leaf("vector", None, length=2),
    "reference": _Leaf("table", None),
    "actuator": _Leaf("table", None),
}

SCHEMA = {
    "seed": _Leaf("int", 0, allowed=_SEED),
    "controller": _Leaf("str", "linear_tracking"),
    "example": _Leaf("str", "3.9"),
    "controller_options": _Leaf("table", {}),
    "gains": _Leaf("table", None),
    "pole_design": _Leaf("str", "none", ("none",) + parametrize.POLE_DESIGNS),
    "scenarios": {
        "n_train": _Leaf("int", 1000, allowed=_at_least(1)),
        "n_validation": _Leaf("int", 500, allowed=_at_least(1)),
        **{
            name: _SCENARIO_KINDS.get(name, _Leaf("any", None))
            for name in scenarios.ScenarioSpec._fields
        },
    },
    "objective": _objective_schema(),
    "tuner": {
        "method": _Leaf("str", "hybrid", METHODS),
        "checkpoint_every": _Leaf("int", 10, allowed=_at_least(0)),
        "pso": {
            "particles": _Leaf("int", 24, allowed=_at_least(2)),
            "generations": _Leaf("int", 20, allowed=_at_least(1)),
            "chunk": _Leaf("int", 5, allowed=_at_least(1)),
            "inertia": _Leaf("float", pso.PSOParams().inertia),
            "cognitive": _Leaf("float", pso.PSOParams().cognitive, allowed=_at_least(0)),
            "social": _Leaf("float", pso.PSOParams().social, allowed=_at_least(0)),
            "max_speed": _Leaf(
                "float", pso.PSOParams().max_speed, allowed=(lambda v: v > 0, "> 0")
            ),
            "boundary": _Leaf("str", "reflect", pso.BOUNDARIES),
        },
        "gradient": {
            name: _Leaf(
                "int" if isinstance(value, int) else "float",
                value,
                allowed=_at_least(0 if name == "patience" else 1) if isinstance(value, int) else (),
            )
            for name, value in gradient.GradientSettings()._asdict().items()
        },
    },
}

PRESETS = {
    "default": {},
    "quick": {
        "scenarios": {"n_train": 48, "n_validation": 48},
        "tuner": {
            "checkpoint_every": 5,
            "pso": {"particles": 8, "generations": 6, "chunk": 3},
            "gradient": {"steps": 20, "chunk": 5, "learning_rate": 0.1},
        },
    },
}


def resolve(config, schema=SCHEMA, where=""):
    """Check ``config`` (a dict, e.g. parsed TOML) against the schema and fill in defaults.

    Raises:
        ValueError: an unknown key (naming the allowed ones), a value of the wrong type, a
            non-finite number or a count out of its range.
    """
    if not isinstance(config, dict):
        raise ValueError(f"[{where.rstrip('.')}] must be a table, got {config!r}")
    unknown = sorted(set(config) - set(schema), key=str)
    if unknown:
        table = f" in [{where.rstrip('.')}]" if where else ""
        raise ValueError(
            f"unknown config key {where}{show_key(unknown[0])}; "
            f"allowed keys{table}: {', '.join(schema)}"
        )
    out = {}
    for key, spec in schema.items():
        name = where + key
        if isinstance(spec, dict):
            out[key] = resolve(config.get(key, {}), spec, name + ".")
        else:
            out[key] = _check_leaf(name, spec, config.get(key, copy.deepcopy(spec.default)))
    return out


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_leaf(name, spec, value):
    if value is None:
        return None
    kind = spec.kind
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config key {name} must be an integer, got {value!r}")
    elif kind == "float":
        if not _is_number(value) or not math.isfinite(value):
            raise ValueError(f"config key {name} must be a number (finite), got {value!r}")
        value = float(value)
    elif kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"config key {name} must be a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise ValueError(
                f"config key {name} must be one of {list(spec.choices)}, got {value!r}"
            )
    elif kind == "vector":
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise ValueError(f"config key {name} must be a list of numbers, got {value!r}")
        if spec.length is not None and len(value) != spec.length:
            raise ValueError(f"config key {name} must have {spec.length} entries, got {value!r}")
    elif kind == "table":
        if not isinstance(value, dict):
            raise ValueError(f"config key {name} must be a table, got {value!r}")
    elif kind == "number_or_table":
        if not (_is_number(value) or isinstance(value, dict)):
            raise ValueError(f"config key {name} must be a number or a table, got {value!r}")
    if spec.allowed and not spec.allowed[0](value):
        raise ValueError(f"config key {name} must be {spec.allowed[1]}, got {value!r}")
    return value


def load_config(path=None, preset=None):
    """The resolved config of a TOML file, of a preset (``default``, ``quick``), or the default.

    Raises:
        ValueError: unknown preset, unreadable TOML, unknown keys or wrong types.
    """
    if path is not None and preset is not None:
        raise ValueError("give either a config file or a preset, not both")
    if path is not None:
        try:
            with open(path, "rb") as f:
                raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: invalid TOML: {err}") from None
        return resolve(raw)
    preset = "default" if preset is None else preset
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return resolve(copy.deepcopy(PRESETS[preset]))


def config_hash(config):
    """A digest of the resolved config and the float precision (checkpoints must match it)."""
    text = json.dumps({"config": config, "dtype": str(jnp.result_type(float))}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Problem(NamedTuple):
    """What a config describes: the nominal ``setup`` (with the book's gains), the free-gain
    ``param``, the ``objective``, the scenario ``sets``, the two batched loss functions and
    the jitted ``costs(gains, batch) -> (n,)`` of every scenario."""

    setup: Any
    param: Any
    objective: Any
    sets: Any
    train: Any
    validation: Any
    costs: Any


def prepare(config):
    """Everything a resolved config describes that needs no tracing: the nominal set-up (with
    the book's gains), the free-gain parametrization, the objective and the scenario spec.

    Raises:
        ValueError, TypeError: naming the config key at fault and what it allows.
    """
    setup = closed_loop_example(config["example"], "example")
    name = config["controller"]
    if name not in REGISTRY:
        raise ValueError(f"config key controller must be one of {sorted(REGISTRY)}, got {name!r}")
    options = dict(config["controller_options"])
    check_options(name, options, "controller_options")
    if "dt" in inspect.signature(REGISTRY[name]).parameters and "dt" not in options:
        options["dt"] = setup.dt
    controller = make(name, **options)
    if controller.dt is not None and controller.dt != setup.dt:
        raise ValueError(
            f"config key controller_options.dt must be the sampling time {setup.dt} s of "
            f"example {config['example']}, got {controller.dt}"
        )
    if controller != setup.controller:
        setup = setup._replace(controller=controller, gains=controller.default_gains)
    # arrays of one dtype, so that the book's and the tuned gains share compiled functions
    dtype = jnp.result_type(float)
    setup = setup._replace(
        gains=jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), setup.gains)
    )
    if config["pole_design"] != "none":
        _check_gain_tables(config["gains"] or {})
        param = parametrize.poles(type(setup.gains), config["pole_design"], config["gains"])
    else:
        param = _free_gains(config, name, setup.gains)
    objective = objectives.Objective(**config["objective"])
    objectives.check_objective(objective)
    if config["tuner"]["method"] != "gradient":
        param.box_bounds  # noqa: B018 - the swarm needs finite bounds: refuse others now
    spec = _spec(config["scenarios"])
    scenarios.check(spec, setup)
    return setup, param, objective, spec


def build(config):
    """The :class:`Problem` of a resolved config (checked by :func:`prepare` first)."""
    setup, param, objective, spec = prepare(config)
    sets = objectives.split(
        spec,
        setup,
        config["seed"],
        config["scenarios"]["n_train"],
        config["scenarios"]["n_validation"],
    )
    train = objectives.objective_fn(setup, objective, sets.train)
    validation = objectives.objective_fn(setup, objective, sets.validation)
    costs = jax.jit(objectives.batch_costs(setup, objective))
    return Problem(setup, param, objective, sets, train, validation, costs)


def cached_problem(config):
    """:func:`build`, memoised for the few most recent configs (with their compiled pieces)."""
    return _cached(config_hash(config), "problem", lambda: build(config))


def _free_gains(config, name, gains):
    free = config["gains"] if config["gains"] is not None else DEFAULT_FREE.get(name)
    if isinstance(free, tuple):
        # the book value as written (str of a float32 is its shortest decimal, e.g. 0.9)
        book = {k: float(str(np.asarray(getattr(gains, k))[()])) for k in free}
        free = {k: {"lo": v / 10, "hi": v * 10, "scale": "log"} for k, v in book.items()}
    if not free:
        raise ValueError(
            f"config table [gains] must name the free gains of {name} among {list(gains._fields)}"
        )
    _check_gain_tables(free)
    return parametrize.parametrize(gains, free)


def _check_gain_tables(free):
    for key, bounds in free.items():
        if not isinstance(bounds, dict):
            raise ValueError(f"config key gains.{show_key(key)} must be a table {{lo, hi, scale}}")
        for field in ("lo", "hi"):
            if field in bounds and not _is_number(bounds[field]):
                raise ValueError(f"config key gains.{show_key(key)}.{field} must be a number")


def _spec(table):
    fields = {}
    for name in scenarios.ScenarioSpec._fields:
        value = table.get(name)
        if value is None:
            continue
        if name == "actuator":
            value = actuator_from_table(value, "scenarios.actuator")
        elif isinstance(value, list):
            value = tuple(value)
        fields[name] = value
    return scenarios.ScenarioSpec(**fields)


# Compiled pieces of recent configs, so that running (or resuming) the same config again in
# one process reuses them instead of recompiling.
_CACHE: collections.OrderedDict = collections.OrderedDict()
_CACHE_SIZE = 4


def _cached(digest, name, make):
    store = _CACHE.setdefault(digest, {})
    _CACHE.move_to_end(digest)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    if name not in store:
        store[name] = make()
    return store[name]


# --- checkpoints ----------------------------------------------------------------------------


def write_atomic(path, data):
    """Write ``data`` (bytes or str) to ``path`` through a synced temporary file and a rename:
    a reader (or a resumed run) sees the old file or the new one, never a torn one."""
    path = Path(path)
    data = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    # the rename itself survives a power cut once the directory entry is synced
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _save(path, meta, trees):
    """Write ``meta`` (JSON) and the pytrees' leaves to ``path`` atomically."""
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
    for label, tree in trees.items():
        for i, leaf in enumerate(jax.tree_util.tree_leaves(tree)):
            arrays[f"{label}/{i}"] = np.asarray(leaf)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomic(path, buffer.getvalue())


def _load_meta(path, digest):
    try:
        with np.load(path) as data:
            meta = json.loads(bytes(data["meta"]).decode())
            arrays = {k: data[k] for k in data.files if k != "meta"}
        if not isinstance(meta, dict):
            raise ValueError("its metadata is not a JSON object")
    # whatever a torn or garbled file makes the readers raise (zip, npy header, JSON)
    except Exception as err:  # noqa: BLE001
        raise ValueError(
            f"checkpoint {path} is corrupt or unreadable ({type(err).__name__}: {err}); "
            "delete it or run without --resume"
        ) from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} has format {meta.get('format')}, expected {FORMAT}")
    if meta.get("config_hash") != digest:
        raise ValueError(
            f"checkpoint {path} was written for another config (hash {meta.get('config_hash')}, "
            f"this config {digest}); resume with the same config and precision, or use a new --out"
        )
    return meta, arrays


def _restore(path, arrays, label, template):
    leaves, treedef = jax.tree_util.tree_flatten(template)
    restored = []
    for i, leaf in enumerate(leaves):
        key = f"{label}/{i}"
        leaf = np.asarray(leaf)
        if key not in arrays or arrays[key].shape != leaf.shape or arrays[key].dtype != leaf.dtype:
            raise ValueError(
                f"checkpoint {path} does not match this run ({label} state leaf {i}); "
                "resume with the same config, or use a new --out"
            )
        restored.append(jnp.asarray(arrays[key]))
    if f"{label}/{len(leaves)}" in arrays:
        raise ValueError(
            f"checkpoint {path} does not match this run ({label} state has more leaves)"
        )
    return jax.tree_util.tree_unflatten(treedef, restored)


# --- the run --------------------------------------------------------------------------------


class _Progress:
    def __init__(self, total, initial, enabled):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="it", dynamic_ncols=True)

    def update(self, n, phase, cost):
        if self.bar is not None:
            self.bar.set_description(phase)
            self.bar.set_postfix(cost=f"{cost:.6g}")
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class _Run(NamedTuple):
    problem: Problem
    digest: str
    ckpt: Path
    meta: dict  # format, config hash, phase, history (mutated as the run goes)
    every: int
    bar: _Progress
    callback: Any


def tune(config, out, resume=False, progress=True, callback=None):
    """Run the tuning described by a resolved ``config`` and write the results to ``out``.

    Args:
        config: a resolved config (:func:`load_config` / :func:`resolve`).
        out: results directory (created).
        resume: continue from ``out/checkpoint.npz``; refuses a corrupt or foreign checkpoint.
        progress: show a tqdm progress bar with the current cost.
        callback: ``callback(phase, iteration)`` after every chunk (e.g. to stop a run).

    Returns:
        The result dict that is written to ``out/result.json``.

    Raises:
        KeyboardInterrupt: after saving a checkpoint, when interrupted (Ctrl-C).
    """
    out = Path(out)
    ckpt = out / "checkpoint.npz"
    digest = config_hash(config)
    arrays = {}
    if resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"no checkpoint {ckpt} to resume; run without --resume")
        meta, arrays = _load_meta(ckpt, digest)
    problem = cached_problem(config)
    tuner = config["tuner"]
    phases = {"pso": ["pso"], "gradient": ["gradient"], "hybrid": ["pso", "gradient"]}
    phases = phases[tuner["method"]]
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "config.json", json.dumps(config, indent=2))
        meta = {"format": FORMAT, "config_hash": digest, "phase": phases[0], "result": None}
        meta["history"] = {"phase": [], "cost": [], "validation": []}
    total = sum(
        tuner["pso"]["generations"] if p == "pso" else tuner["gradient"]["steps"] for p in phases
    )
    bar = _Progress(total, len(meta["history"]["cost"]), progress)
    run = _Run(problem, digest, ckpt, meta, tuner["checkpoint_every"], bar, callback)
    key = jax.random.fold_in(jax.random.key(config["seed"]), 7)
    start = time.perf_counter()
    try:
        if meta["phase"] == "pso":
            best = _run_pso(run, tuner["pso"], key, arrays)
            meta["result"] = "box"
            meta["phase"] = "gradient" if "gradient" in phases else "done"
            _save(ckpt, meta, {"result": best})
            arrays = {}
        elif meta["result"] is not None:
            template = np.zeros(problem.param.size, jnp.result_type(float))
            best = _restore(ckpt, arrays, "result", template)
        else:
            theta = _cached(digest, "theta", lambda: jax.jit(problem.param.theta))
            best = theta(problem.param.template)
        if meta["phase"] == "gradient":
            convert = _cached(digest, "theta_of_box", lambda: jax.jit(problem.param.theta_of_box))
            theta0 = convert(best) if meta["result"] == "box" else best
            best = _run_gradient(run, tuner["gradient"], theta0, best, arrays)
            meta["result"] = "theta"
            meta["phase"] = "done"
            _save(ckpt, meta, {"result": best})
    finally:
        bar.close()
    param = problem.param
    to_design = param.design_from_box if meta["result"] == "box" else param.design
    design = _cached(digest, "design_" + meta["result"], lambda: jax.jit(to_design))(best)
    result = _report(config, problem, design, meta["history"], time.perf_counter() - start)
    write_atomic(out / "result.json", json.dumps(result, indent=2))
    _plots(out, problem, digest, param.gains_of(design), meta["history"], result["gains"])
    return result


def _due(done, saved, total, every):
    """Checkpoint now? At the end of a phase, and on crossing a multiple of ``every``."""
    return done >= total or (every > 0 and done // every > saved // every)


def _truncate(history, iterations, validations):
    """Keep the history consistent with a state that completed ``iterations`` in all."""
    del history["phase"][iterations:], history["cost"][iterations:]
    del history["validation"][validations:]


def _swarm(problem, cfg, key):
    """The jitted ``init() -> PSOState`` and ``advance(state, n)`` of the swarm phase."""
    param = problem.param
    lower, upper = param.box_bounds
    swarm = pso.pso(cfg["particles"], lower, upper, cfg["boundary"])
    params = pso.PSOParams(cfg["inertia"], cfg["cognitive"], cfg["social"], cfg["max_speed"])
    k_init, k_run = jax.random.split(key)

    @jax.jit
    def init():
        # the book's gains are particle 0: the swarm never ends worse than them
        start = jnp.clip(param.box(param.template), swarm.lower, swarm.upper)
        return pso.place(swarm.init(k_init, params), start[None])

    fitness = jax.vmap(lambda b: problem.train(param.gains_from_box(b)))
    advance = jax.jit(lambda s, n: pso.run(swarm, params, fitness, k_run, s, n), static_argnums=1)
    return init, advance


def _settle(pending):
    """Wait for the computation an interrupt left in flight: a process that exits while the
    runtime still computes can crash on the way out."""
    try:
        jax.block_until_ready(pending)
    except Exception:  # noqa: BLE001 - a failed chunk is discarded anyway
        pass


def _run_pso(run, cfg, key, arrays):
    """The swarm phase; returns the best box point (d,)."""
    meta = run.meta
    init, advance = _cached(run.digest, "pso", lambda: _swarm(run.problem, cfg, key))
    state = init()
    if arrays:
        state = _restore(run.ckpt, arrays, "pso", state)
    history, total = meta["history"], cfg["generations"]
    saved = int(state.generation)
    pending = None
    try:
        while int(state.generation) < total:
            n = min(cfg["chunk"], total - int(state.generation))
            pending = advance(state, n)
            new, (best, _) = pending
            best = np.asarray(best).tolist()  # blocks until the chunk is complete
            state = new
            history["phase"] += ["pso"] * n
            history["cost"] += best
            done = int(state.generation)
            run.bar.update(n, "swarm", best[-1])
            if _due(done, saved, total, run.every):
                _save(run.ckpt, meta, {"pso": state})
                saved = done
            if run.callback is not None:
                run.callback("pso", done)
    except KeyboardInterrupt:
        _settle(pending)
        _truncate(history, int(state.generation), len(history["validation"]))
        _save(run.ckpt, meta, {"pso": state})
        raise
    return state.global_position


def _run_gradient(run, cfg, theta0, start, arrays):
    """The gradient phase from ``theta0``; returns the selected ``theta`` (d,).

    ``start`` (the previous phase's result) is saved with every checkpoint."""
    param, meta, problem = run.problem.param, run.meta, run.problem
    settings = gradient.GradientSettings(**cfg)
    tuner = _cached(
        run.digest,
        "gradient",
        lambda: gradient.gradient_tuner(
            lambda th: problem.train(param.gains(th)),
            settings,
            lambda th: problem.validation(param.gains(th)),
        ),
    )
    state = tuner.init(theta0)
    if any(k.startswith("gradient/") for k in arrays):
        state = _restore(run.ckpt, arrays, "gradient", state)
    history = meta["history"]
    offset = len(history["cost"]) - int(state.step)
    n_val = len(history["validation"])
    saved = int(state.step)
    if n_val == 0:
        history["validation"].append([offset, float(state.val_last)])
        n_val = 1
    pending = None
    try:
        while not tuner.done(state):
            n = min(settings.chunk, settings.steps - int(state.step))
            new, losses = pending = tuner.run(state, n)
            new = pending = tuner.validate(new)
            losses = np.asarray(losses).tolist()  # blocks until the chunk is complete
            val = float(new.val_last)
            state = new
            done = int(state.step)
            history["phase"] += ["gradient"] * n
            history["cost"] += losses
            history["validation"].append([offset + done, val])
            n_val = len(history["validation"])
            run.bar.update(n, "gradient", losses[-1])
            if _due(done, saved, settings.steps, run.every) or tuner.done(state):
                _save(run.ckpt, meta, {"result": start, "gradient": state})
                saved = done
            if run.callback is not None:
                run.callback("gradient", done)
    except KeyboardInterrupt:
        _settle(pending)
        _truncate(history, offset + int(state.step), n_val)
        _save(run.ckpt, meta, {"result": start, "gradient": state})
        raise
    return tuner.result(state)[0]


def _report(config, problem, design, history, wall):
    param, setup, objective, sets = problem.param, problem.setup, problem.objective, problem.sets
    tuned = param.gains_of(design)
    book_gains = setup.gains
    stats = {
        name: objectives.summary(problem.costs(gains, batch), objective)
        for name, gains, batch in (
            ("train_book", book_gains, sets.train),
            ("train_tuned", tuned, sets.train),
            ("validation_book", book_gains, sets.validation),
            ("validation_tuned", tuned, sets.validation),
        )
    }
    return {
        "controller": config["controller"],
        "example": config["example"],
        "method": config["tuner"]["method"],
        "free": list(param.names),
        "gains": param.free_values(design),
        "book_gains": param.free_values(param.template),
        "all_gains": {k: np.asarray(v).tolist() for k, v in tuned._asdict().items()},
        "initial_cost": stats["train_book"]["cost"],
        "final_cost": stats["train_tuned"]["cost"],
        "train": {"book": stats["train_book"], "tuned": stats["train_tuned"]},
        "validation": {"book": stats["validation_book"], "tuned": stats["validation_tuned"]},
        "n_train": int(config["scenarios"]["n_train"]),
        "n_validation": int(config["scenarios"]["n_validation"]),
        "history": history,
        "wall_time_s": wall,
        "config": config,
    }


def _plots(out, problem, digest, tuned, history, tuned_values):
    """``convergence.png`` (cost per iteration) and ``trajectories.png`` (book vs tuned)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cost = np.asarray(history["cost"], float)
    phase = np.asarray(history["phase"])
    fig, ax = plt.subplots(figsize=(7, 4))
    it = np.arange(1, len(cost) + 1)
    for name, label, color in (
        ("pso", "swarm: global best", "C1"),
        ("gradient", "gradient: train", "C0"),
    ):
        mask = phase == name
        if mask.any():
            ax.plot(it[mask], cost[mask], color=color, label=label)
    if history["validation"]:
        v = np.asarray(history["validation"], float)
        ax.plot(v[:, 0], v[:, 1], "o", ms=3, color="C2", label="gradient: validation")
    ax.set(xlabel="iteration (generation or step)", ylabel="cost", yscale="log")
    ax.set_title("tuning convergence")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=110)
    plt.close(fig)

    setup, batch = problem.setup, problem.sets.validation
    costs = np.asarray(problem.costs(setup.gains, batch))
    picks = np.argsort(costs)[-3:][::-1]  # the book gains' three worst validation scenarios
    rollouts = _cached(digest, "rollouts", lambda: _rollouts(setup))
    chosen = jax.tree_util.tree_map(lambda x: x[picks], batch)
    runs = {"book": rollouts(setup.gains, chosen), "tuned": rollouts(tuned, chosen)}
    fig, (ax_path, ax_err) = plt.subplots(1, 2, figsize=(13, 5))
    t = np.arange(setup.steps + 1) * setup.dt
    ref = np.stack([np.asarray(a) for a in _cached(digest, "path", lambda: _path(setup))], -1)
    ax_path.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    for j, i in enumerate(picks):
        for who, style in (("book", ":"), ("tuned", "-")):
            q, e = (np.asarray(a[j]) for a in runs[who])
            label = f"{who}, validation scenario {i}"
            ax_path.plot(q[:, 0], q[:, 1], style, color=f"C{j}", lw=1.3, label=label)
            ax_err.plot(t, e, style, color=f"C{j}", lw=1.3, label=label)
        ax_path.plot(q[0, 0], q[0, 1], "o", color=f"C{j}")
    ax_path.set(
        xlabel="x [m]", ylabel="y [m]", aspect="equal", title="paths: book (dotted) vs tuned"
    )
    ax_path.legend(fontsize=7)
    ax_path.grid(alpha=0.3)
    ax_err.set(xlabel="t [s]", ylabel="position error [m]", yscale="log", title="position error")
    ax_err.grid(alpha=0.3, which="both")
    tuned_text = ", ".join(f"{k} = {_fmt(v, 4)}" for k, v in tuned_values.items())
    fig.suptitle(
        f"{setup.title}; tuned: {tuned_text}. The book gains' three worst validation scenarios"
    )
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=110)
    plt.close(fig)


def _rollouts(setup):
    """Jitted ``(gains, batch) -> (poses, position errors)`` of a few scenarios."""
    from diffwmr.metrics import errors

    def one(gains, scenario):
        r = scenarios.simulate_scenario(setup, gains, scenario)
        return r.q, errors(r, setup.reference).position

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def _path(setup):
    """The reference positions ``(x_r, y_r)`` at the set-up's samples."""
    ref = jax.jit(jax.vmap(setup.reference.sample))(jnp.arange(setup.steps + 1) * setup.dt)
    return np.asarray(ref.x), np.asarray(ref.y)


def format_table(result):
    """A plain-text table: book vs tuned gains, and train/validation costs."""
    rows = [("", "book", "tuned")]
    for name in result["free"]:
        rows.append((name, _fmt(result["book_gains"][name]), _fmt(result["gains"][name])))
    rows.append(("train cost", _fmt(result["initial_cost"]), _fmt(result["final_cost"])))
    rows.append(
        (
            "validation cost",
            _fmt(result["validation"]["book"]["cost"]),
            _fmt(result["validation"]["tuned"]["cost"]),
        )
    )
    rows.append(
        (
            "validation diverged",
            f"{100 * result['validation']['book']['diverged']:.1f} %",
            f"{100 * result['validation']['tuned']['diverged']:.1f} %",
        )
    )
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    lines = [
        "  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _fmt(value, digits=6):
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v, digits) for v in value) + "]"
    return f"{value:.{digits}g}"
