"""Tiles on every device (issue 42): ``simulate``'s own reduced batch (tiled from 8192
starts, :mod:`diffwmr._tiles`) against ``vmap(simulate)`` over the same starts, split over
the devices (:func:`diffwmr.scenarios.scenario_sharding`), on 1 and on 2 CPU devices
(``--xla_force_host_platform_device_count``), each in a fresh process, interleaved, best of
``--repeats``. Run:

    python -m experiments.bench.tiles [--sizes 1024 16384 65536] [--steps 300]

It writes ``tiles.md`` next to itself.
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


def child(sizes, steps, repeats):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffwmr import book, metrics
    from diffwmr.scenarios import scenario_sharding

    setup = book.example("3.9")._replace(steps=steps)
    accumulate = metrics.Running(fields=("ise_position",))
    vmapped = jax.jit(jax.vmap(lambda q: setup.run(q0=q, accumulate=accumulate)))
    jitted = jax.jit(lambda q: setup.run(q0=q, accumulate=accumulate))
    rows = []
    for n in sizes:
        rng = np.random.default_rng(0)
        q0 = np.asarray(setup.q0) + rng.uniform(-1, 1, (n, 3)) * np.array([0.3, 0.3, 1.0])
        q0 = jax.device_put(jnp.asarray(q0, jnp.float32), scenario_sharding())
        runs = {
            "simulate": lambda: setup.run(q0=q0, accumulate=accumulate),
            "jit(simulate)": lambda: jitted(q0),
            "vmap": lambda: vmapped(q0),
        }
        best = {name: math.inf for name in runs}
        devices = {name: len(jax.block_until_ready(run()).q.sharding.device_set)
                   for name, run in runs.items()}  # fmt: skip
        for _ in range(repeats):
            for name, run in runs.items():
                tic = time.perf_counter()
                jax.block_until_ready(run())
                best[name] = min(best[name], time.perf_counter() - tic)
        rates = {name: n * steps / s for name, s in best.items()}
        rows.append(dict(devices=len(jax.devices()), n=n, rates=rates, spans=devices))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[1024, 16384, 65536])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.sizes, args.steps, args.repeats)))
        return
    from experiments.bench import host, isa

    rows = []
    for devices in (1, 2):
        env = dict(os.environ)
        flag = f"--xla_force_host_platform_device_count={devices}"
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flag}".strip()
        command = [sys.executable, "-m", "experiments.bench.tiles", "--child", "--sizes"]
        command += [str(n) for n in args.sizes]
        command += ["--steps", str(args.steps), "--repeats", str(args.repeats)]
        out = subprocess.run(command, env=env, check=True, capture_output=True, text=True)
        rows += json.loads(out.stdout.strip().splitlines()[-1])
    lines = [
        f"{host()}, vector ISA: {isa()}; Example 3.9's law, {args.steps} steps, float32, "
        "position ISE reduced in the scan; starts split over the devices; best of "
        f"{args.repeats} interleaved rounds (a shared host). Scenario-steps/s. *simulate*: "
        "called eagerly on the split starts (its gains, reference and plant are the program's "
        "inputs: below 8192 starts it runs slower than the jitted closures, which fold them "
        "as constants); *jit(simulate)*, *jit(vmap)*: `jax.jit` of a closure over the set-up, "
        "`simulate` on the batch or `vmap` of it over the starts; *spans*: the devices "
        "`simulate`'s result is split over.",
        "",
        "| devices | n | simulate | jit(simulate) | jit(vmap) | simulate / jit(vmap) | "
        "jit(simulate) / jit(vmap) | spans |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        s, j, v = (r["rates"][name] for name in ("simulate", "jit(simulate)", "vmap"))
        lines.append(
            f"| {r['devices']} | {r['n']} | {s:.3g} | {j:.3g} | {v:.3g} | {s / v:.2f} | "
            f"{j / v:.2f} | {r['spans']['simulate']} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    (HERE / "tiles.md").write_text(text)


if __name__ == "__main__":
    main()
