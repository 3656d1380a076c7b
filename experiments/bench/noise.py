"""Noise at the kernel's speed (issue 42): the Monte Carlo study of Example 3.9 under the
standard conditions (``diffwmr.config.STANDARD_SCENARIOS``: starts, 1 cm / 0.02 rad
measurement noise, 5 % wheel slip, a delay of 0–6 steps, saturation, the model's mismatch)
against the same study without its noise and against the law's noise-free rollout (the
kernel: ``simulate(..., accumulate=...)`` over the same number of starts), side by side in one
process, interleaved, best of ``--repeats``; on 1 and on 2 CPU devices
(``--xla_force_host_platform_device_count``), each in a fresh process. Run:

    python -m experiments.bench.noise [--n 65536] [--repeats 5] [--dtype float32]

It writes ``noise.md`` next to itself (``python -m experiments.bench --only noise``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent


def _best(fn, repeats):
    best = math.inf
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - tic)
    return best


def child(n, repeats, dtype):
    """In this process: scenario-steps/s of the kernel, the noise-free study and the study
    under the standard conditions, interleaved (one round of each, ``repeats`` rounds)."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import jax.numpy as jnp
    import numpy as np

    from diffwmr import book, config
    from diffwmr import montecarlo as mc
    from diffwmr.metrics import Criteria, RunningMetrics
    from diffwmr.montecarlo.study import criteria_for
    from diffwmr.scenarios import scenario_sharding

    setup = book.example("3.9")
    standard = config.scenario_spec(config.STANDARD_SCENARIOS, setup)
    quiet = standard._replace(measurement_std=None, slip_std=None)
    criteria = Criteria(**config.STANDARD_CRITERIA)
    studies = {
        name: mc.Study(setup, spec, n, 0, criteria, n, None)
        for name, spec in (("standard", standard), ("noise-free study", quiet))
    }
    sharding = scenario_sharding()
    rng = np.random.default_rng(0)
    q0 = np.asarray(setup.q0) + rng.uniform(-1, 1, (n, 3)) * np.array([0.3, 0.3, 2.0])
    q0 = jax.device_put(jnp.asarray(q0, jnp.result_type(float)), sharding)
    accumulate = RunningMetrics(criteria_for(criteria, standard, setup))
    kernel = jax.jit(
        jax.vmap(lambda q: setup.run(q0=q, accumulate=accumulate).value), out_shardings=sharding
    )
    runs = {
        "kernel": lambda: jax.block_until_ready(kernel(q0)),
        **{name: (lambda s=s: s()) for name, s in studies.items()},
    }
    for run in runs.values():
        run()  # compile
    best = {name: math.inf for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            best[name] = min(best[name], _best(run, 1))
    steps = setup.steps
    return {
        "devices": len(jax.devices()),
        "n": n,
        "steps": steps,
        "dtype": dtype,
        "rates": {name: n * steps / s for name, s in best.items()},
    }


def run_child(devices, n, repeats, dtype):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    out = subprocess.run(
        [sys.executable, "-m", "experiments.bench.noise", "--child", str(n), str(repeats), dtype],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(rows, repeats):
    from experiments.bench import host, isa

    lines = [
        f"{host()}, vector ISA: {isa()}; Example 3.9 (910 steps of 0.033 s), "
        f"{rows[0]['dtype']}; best of {repeats} interleaved rounds in one process per device "
        "count (the host is shared with other jobs). Scenario-steps/s; *standard*: the study "
        "under `STANDARD_SCENARIOS` (measurement noise, slip, delay, saturation, mismatch, "
        "starts); *noise-free study*: the same without measurement noise and slip; *kernel*: "
        "the law's noise-free rollout of the same starts reduced in the scan (no delay, "
        "saturation or mismatch).",
        "",
        "| devices | n | kernel | noise-free study | standard | standard / kernel | "
        "standard / noise-free study |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        k, q, s = (r["rates"][name] for name in ("kernel", "noise-free study", "standard"))
        lines.append(
            f"| {r['devices']} | {r['n']} | {k:.3g} | {q:.3g} | {s:.3g} | {s / k:.2f} | "
            f"{s / q:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=65536)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--devices", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=HERE / "noise.md")
    args = parser.parse_args(argv)
    if args.child:
        n, repeats, dtype = args.child
        print(json.dumps(child(int(n), int(repeats), dtype)))
        return
    rows = [run_child(d, args.n, args.repeats, args.dtype) for d in args.devices]
    text = table(rows, args.repeats)
    print(text)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
