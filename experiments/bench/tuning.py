"""Tuning benchmarks (issue 6): our swarm vs pyswarms and evosax's PSO at equal numbers of
objective evaluations, and our gradient tuner vs scipy.optimize.minimize (L-BFGS-B with
finite differences) on a NumPy simulation.

The problem: the book's Example 3.9 law (linear tracking on the figure eight, Ts = 0.033,
910 steps) with free ``(ζ, g)`` searched in ``(log ζ, log g)`` over ``ζ ∈ [0.1, 10]``,
``g ∈ [1, 1000]``; the default tuning objective (ISE of position + 0.01 ISE of heading +
1e-6 smoothness, divergence penalised) averaged over perturbed starts. Every method's result
is re-scored with the same diffwmr objective. All runs in one precision, in this process; times
are wall-clock seconds after compilation (compile times are listed apart), ratios are against
our implementation. Run:

    python -m experiments.bench.tuning [--quick]                  # float64: swarms and gradient
    python -m experiments.bench.tuning --dtype float32 [--quick]  # the swarms in float32

float32 is the precision ``diffwmr tune`` runs in; its NumPy objective for pyswarms is float32
too. The gradient section runs only in float64: scipy's finite differences need it.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from importlib import metadata
from pathlib import Path

import jax

import diffwmr  # noqa: E402

diffwmr.use_every_core()  # as the diffwmr command does: one CPU device per core

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffwmr import book, scenarios  # noqa: E402
from experiments.bench import host as bench_host  # noqa: E402
from tuning import gradient, objectives, parametrize, pso  # noqa: E402

OUT = {
    "float64": Path(__file__).with_suffix(".md"),
    "float32": Path(__file__).parent / "tuning_float32.md",
}
W, C1, C2 = 0.7298, 1.49618, 1.49618  # the same PSO coefficients for every swarm


def problem(n):
    setup = book.example("3.9")
    setup = setup._replace(gains=jax.tree_util.tree_map(jnp.asarray, setup.gains))
    spec = scenarios.ScenarioSpec(q0_box=(0.3, 0.3, 0.6))
    batch = scenarios.sample(spec, setup, 0, n)
    # the objective of the docstring, which NumpyObjective computes too (the tuning config's
    # defaults have since moved to success-first goals, which it does not)
    objective = objectives.Objective(ise_position=1.0, ise_heading=0.01, smoothness=1e-6)
    param = parametrize.parametrize(
        setup.gains, {"zeta": (0.1, 10.0, "log"), "g": (1.0, 1000.0, "log")}
    )
    return setup, batch, objective, param


# --- the same law and cost in NumPy, for pyswarms and scipy --------------------------------


class NumpyObjective:
    """Example 3.9 rollouts of many gain sets × scenarios at once, NumPy-vectorised, in the
    precision of the batch's starts."""

    def __init__(self, setup, batch, objective):
        self.q0 = np.asarray(batch.q0)
        self.dtype = self.q0.dtype
        t = np.arange(setup.steps + 1) * setup.dt
        ref = jax.vmap(setup.reference.sample)(jnp.asarray(t, self.dtype))
        self.ref = {
            k: np.asarray(getattr(ref, k), self.dtype) for k in ("x", "y", "phi", "v", "omega")
        }
        self.dt, self.steps, self.o = setup.dt, setup.steps, objective

    def __call__(self, box):
        """Costs (p,) of the box points ``box`` (p, 2) = ``(log ζ, log g)``."""
        box = np.atleast_2d(box).astype(self.dtype)
        zeta, g = np.exp(box[:, :1]), np.exp(box[:, 1:])  # (p, 1) against (1, n) scenarios
        q0 = self.q0[None]
        x, y, phi = (np.repeat(q0[..., i], len(box), 0) for i in range(3))
        r, dt, o = self.ref, self.dt, self.o
        ise_p = np.zeros_like(x)
        ise_h = np.zeros_like(x)
        rough = np.zeros_like(x)
        worst = np.zeros_like(x)
        u_prev, start = None, None
        for k in range(self.steps + 1):
            dx, dy = r["x"][k] - x, r["y"][k] - y
            ep = (r["phi"][k] - phi + np.pi) % (2 * np.pi) - np.pi
            d2 = dx * dx + dy * dy
            ise_p += d2
            ise_h += ep * ep
            worst = np.maximum(worst, np.sqrt(d2))
            start = np.sqrt(d2) if k == 0 else start  # the bound is measured from e_pos(0)
            if k == self.steps:
                break
            c, s = np.cos(phi), np.sin(phi)
            ex, ey = c * dx + s * dy, -s * dx + c * dy
            vr, wr = r["v"][k], r["omega"][k]
            K = 2 * zeta * np.sqrt(wr * wr + g * vr * vr)
            v = vr * np.cos(ep) + K * ex
            w = wr + g * vr * ey + K * ep
            if u_prev is not None:
                rough += (v - u_prev[0]) ** 2 + (w - u_prev[1]) ** 2
            u_prev = (v, w)
            x, y = x + dt * v * c, y + dt * v * s
            phi = (phi + dt * w + np.pi) % (2 * np.pi) - np.pi
        with np.errstate(invalid="ignore", over="ignore"):
            cost = o.ise_position * ise_p * dt + o.ise_heading * ise_h * dt
            cost = cost + o.smoothness * rough / dt
            bad = ~np.isfinite(cost) | ~(worst <= start + o.bound)
        # the lexicographic score of tuning.objectives: diverged count, then mean cost
        regular = np.where(bad, 0.0, cost)
        mean = regular.sum(axis=1) / np.maximum((~bad).sum(axis=1), 1)
        return bad.sum(axis=1) + mean / (1.0 + mean)


def interleaved(fns, rounds):
    """Best wall time of each callable over ``rounds`` rounds run one after another (so
    that a load spike on the shared machine hits every method alike), and its last output."""
    best = dict.fromkeys(fns, math.inf)
    out = {}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            out[name] = jax.block_until_ready(fn())
            best[name] = min(best[name], time.perf_counter() - start)
    return best, out


def compiled(fn):
    """``(jitted fn, compile seconds)``."""
    fn = jax.jit(fn)
    start = time.perf_counter()
    fn.lower().compile()
    return fn, time.perf_counter() - start


# --- swarms ---------------------------------------------------------------------------------


def bench_swarms(setup, batch, objective, param, particles, generations, rounds):
    J = objectives.objective_fn(setup, objective, batch)
    fitness = jax.vmap(lambda b: J(param.gains_from_box(b)))
    lower, upper = param.box_bounds
    score = jax.jit(fitness)
    fns, compile_s, missing = {}, {}, []

    # ours: one lax.scan over the generations, the scenarios sharded over every device
    # (the objective's default) and over one device
    swarm = pso.pso(particles, lower, upper)
    params = pso.PSOParams(W, C1, C2)
    k_init, k_run = jax.random.split(jax.random.key(0))
    J_one = objectives.objective_fn(setup, objective, batch, devices=jax.devices()[:1])
    fitness_one = jax.vmap(lambda b: J_one(param.gains_from_box(b)))

    def ours(fitness=fitness):
        state = swarm.init(k_init, params)
        state, _ = pso.run(swarm, params, fitness, k_run, state, generations)
        return state.global_position

    ours_name = f"diffwmr + tuning.pso (jit, lax.scan), {jax.device_count()} CPU devices"
    fns[ours_name], compile_s[ours_name] = compiled(ours)
    if jax.device_count() > 1:
        name = "diffwmr + tuning.pso (jit, lax.scan), 1 CPU device"
        fns[name], compile_s[name] = compiled(lambda: ours(fitness_one))

    # evosax PSO, same fitness, ask/tell in a lax.scan; evosax has no bounds: we clip
    try:
        from evosax.algorithms import PSO

        es = PSO(population_size=particles, solution=jnp.zeros(len(lower)))
        es_params = es.default_params.replace(inertia_coeff=W, cognitive_coeff=C1, social_coeff=C2)

        def evosax_run():
            key = jax.random.key(1)
            x0 = lower + (upper - lower) * jax.random.uniform(key, (particles, len(lower)))
            st = es.init(key, x0, fitness(x0), es_params)

            def gen(st, k):
                x, st = es.ask(k, st, es_params)
                x = jnp.clip(x, lower, upper)
                st, _ = es.tell(k, x, fitness(x), st, es_params)
                return st, None

            keys = jax.random.split(jax.random.key(2), generations - 1)
            st, _ = jax.lax.scan(gen, st, keys)
            return st.best_solution

        name = f"evosax {metadata.version('evosax')} PSO (same JAX objective)"
        fns[name], compile_s[name] = compiled(evosax_run)
    except ImportError as err:
        missing.append(f"evosax: not available ({err})")

    # pyswarms GlobalBestPSO, NumPy-vectorised objective of the same law
    try:
        import logging

        import pyswarms

        logging.getLogger("pyswarms").setLevel(logging.ERROR)
        f_np = NumpyObjective(setup, batch, objective)
        check = param.box(setup.gains)[None]
        rtol = 1e-8 if f_np.dtype == np.float64 else 1e-4
        np.testing.assert_allclose(f_np(np.asarray(check)), score(check), rtol=rtol)

        def pyswarms_run():
            np.random.seed(0)
            opt = pyswarms.single.GlobalBestPSO(
                particles, len(lower), {"c1": C1, "c2": C2, "w": W}, bounds=(lower, upper)
            )
            return opt.optimize(f_np, iters=generations, verbose=False)[1]

        name = f"pyswarms {pyswarms.__version__} (NumPy objective)"
        fns[name], compile_s[name] = pyswarms_run, 0.0
    except ImportError as err:
        missing.append(f"pyswarms: not available ({err})")

    times, out = interleaved(fns, rounds)
    rows = {
        name: (times[name], float(score(np.asarray(out[name])[None])[0]), compile_s[name])
        for name in fns
    }
    rows.update(dict.fromkeys(missing))
    return rows, times[ours_name]


# --- gradient -------------------------------------------------------------------------------


def bench_gradient(setup, batch, objective, param, steps, rounds):
    from scipy.optimize import minimize

    fns, compile_s, work, results = {}, {}, {}, {}
    for mode in ("forward", "reverse"):
        J = objectives.objective_fn(setup, objective, batch, gradient=mode)
        settings = gradient.GradientSettings(
            steps=steps, learning_rate=0.05, chunk=steps, patience=0
        )
        tuner = gradient.gradient_tuner(lambda th, J=J: J(param.gains(th)), settings)
        state0 = tuner.init(param.theta(setup.gains))
        start = time.perf_counter()
        tuner.run.lower(state0, steps).compile()
        name = f"diffwmr + tuning.gradient (Adam, {steps} steps, {mode}-mode gradients)"
        compile_s[name] = time.perf_counter() - start
        fns[name] = lambda tuner=tuner, state0=state0: tuner.run(state0, steps)[0]
        work[name] = f"{steps} value+grad"
        results[name] = tuner.result
    ours_name = next(iter(fns))
    f_np = NumpyObjective(setup, batch, objective)
    lower, upper = param.box_bounds
    box0 = np.asarray(param.box(setup.gains))

    def scipy_run():
        return minimize(
            lambda b: float(f_np(b[None])[0]),
            box0,
            method="L-BFGS-B",
            bounds=list(zip(lower, upper)),
        )

    sp_name = "scipy L-BFGS-B, finite differences, NumPy simulation"
    fns[sp_name], compile_s[sp_name] = scipy_run, 0.0
    times, out = interleaved(fns, rounds)
    J = objectives.objective_fn(setup, objective, batch)
    box_score = jax.jit(lambda b: J(param.gains_from_box(b)))
    scores = {
        name: float(box_score(param.box_of_theta(np.asarray(result(out[name])[0]))))
        for name, result in results.items()
    }
    scores[sp_name] = float(box_score(jnp.asarray(out[sp_name].x)))
    work[sp_name] = f"{out[sp_name].nfev} evaluations"
    rows = {name: (times[name], scores[name], compile_s[name], work[name]) for name in fns}
    return rows, times[ours_name]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    p.add_argument(
        "--dtype", choices=tuple(OUT), default="float64", help="precision (float32: swarms only)"
    )
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    n, particles, generations, steps = (32, 8, 4, 10) if args.quick else (200, 16, 15, 60)
    rounds = 1 if args.quick else 3
    setup, batch, objective, param = problem(n)
    book_cost = objectives.decode(objectives.objective_fn(setup, objective, batch)(setup.gains))[1]
    swarm_rows, t_swarm = bench_swarms(
        setup, batch, objective, param, particles, generations, rounds
    )
    lines = [
        f"# Tuning benchmarks ({args.dtype})",
        "",
        f"Example 3.9 law, {n} perturbed starts × {setup.steps} steps, {args.dtype}, "
        f"{bench_host()} as "
        f"{jax.device_count()} {jax.default_backend()} device(s) (one per core, as the "
        f"`diffwmr` command sets up; the objective shards its scenarios over them), "
        f"jax {jax.__version__}. "
        f"Book gains (ζ = 0.9, g = 85): cost {book_cost:.6g}. Load average during the run "
        f"{os.getloadavg()[0]:.1f} (the machine is shared): each time is the best of "
        f"{rounds} interleaved rounds.",
        "",
        f"## Swarm: {particles} particles × {generations} generations "
        f"= {particles * generations} objective evaluations each",
        "",
        "| method | wall time [s] | time / ours | final cost | compile [s] |",
        "|---|---|---|---|---|",
    ]
    for name, row in swarm_rows.items():
        if row is None:
            lines.append(f"| {name} | – | – | – | – |")
            continue
        t, cost, comp = row
        cost = objectives.decode(cost)[1]  # the score's cost (no scenario diverges here)
        lines.append(f"| {name} | {t:.3f} | {t / t_swarm:.2f} | {cost:.6g} | {comp:.2f} |")
    lines += [
        "",
        "evosax's PSO has no box handling: its positions are clipped to the box before "
        f"evaluation. pyswarms uses its default periodic boundary handling; its NumPy objective "
        f"computes in {args.dtype}."
        + (
            " The same seed draws other starts in float32 than in float64 (JAX's random "
            "numbers depend on the dtype), so the costs of the two tables differ."
            if args.dtype == "float32"
            else ""
        ),
    ]
    if args.dtype == "float64":
        grad_rows, t_grad = bench_gradient(setup, batch, objective, param, steps, rounds)
        lines += [
            "",
            "## Gradient tuner vs scipy",
            "",
            "| method | wall time [s] | time / ours | final cost | work | compile [s] |",
            "|---|---|---|---|---|---|",
        ]
        for name, (t, cost, comp, work) in grad_rows.items():
            cost = objectives.decode(cost)[1]
            lines.append(
                f"| {name} | {t:.3f} | {t / t_grad:.2f} | {cost:.6g} | {work} | "
                f"{max(comp, 0):.2f} |"
            )
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.quick:
        OUT[args.dtype].write_text(text)
        print(f"wrote {OUT[args.dtype]}")


if __name__ == "__main__":
    main()
