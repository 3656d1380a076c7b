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


def build_c(directory, dtype):
    """anchor_noisy.c compiled as anchor_c builds anchor.c; its ``study`` function, or None
    without a C compiler."""
    import ctypes
    import shutil

    import numpy as np

    from experiments.bench.anchor_c import FLAGS

    if shutil.which("cc") is None:
        return None
    library = Path(directory) / f"anchor_noisy_{dtype}.so"
    double = ("-DDOUBLE",) if dtype == "float64" else ()
    source = HERE / "anchor_noisy.c"
    subprocess.run(["cc", *FLAGS, *double, str(source), "-o", str(library), "-lm"], check=True)
    fn = getattr(ctypes.CDLL(str(library)), "study_f64" if double else "study_f32")
    real = ctypes.c_double if double else ctypes.c_float
    arrays = lambda t: np.ctypeslib.ndpointer(np.dtype(t), flags="C_CONTIGUOUS")
    fn.argtypes = [
        ctypes.c_int, ctypes.c_int, *[real] * 5, *[arrays(dtype)] * 3, ctypes.c_int,
        *[arrays(dtype)] * 5, arrays("int32"), *[arrays("uint32")] * 2, *[arrays(dtype)] * 3,
    ]  # fmt: skip
    return fn


def c_study(fn, setup, spec, n, dtype):
    """``(run, (rms, max error))``: the C study of the scenarios ``0 … n-1`` of ``spec`` (drawn
    by :func:`diffwmr.scenarios.sample`) and a call that runs it again."""
    import jax
    import numpy as np

    from diffwmr.scenarios import sample
    from experiments.bench.rollout import figure_eight_numpy

    s = jax.device_get(sample(spec, setup, 0, n))
    t = np.arange(setup.steps + 1) * setup.dt
    ref = np.ascontiguousarray(np.stack(figure_eight_numpy(t), -1), dtype)
    words = np.asarray(jax.random.key_data(s.key), np.uint32)
    sigma = np.concatenate([np.asarray(spec.measurement_std), np.asarray(spec.slip_std)])
    max_delay = int(spec.delay[1])
    per = lambda a, t=dtype: np.ascontiguousarray(a, t)
    q0 = per(s.q0)
    fixed = dict(
        L=per(s.model.plant.L), r=per(s.model.plant.r), delay=per(s.actuator.delay.steps, np.int32),
        k0=per(words[:, 0], np.uint32), k1=per(words[:, 1], np.uint32),
    )  # fmt: skip
    ring = np.empty(2 * (max_delay + 1) * n, dtype)
    rms, err_max = np.empty(n, dtype), np.empty(n, dtype)
    u_max = per(spec.actuator.u_max)

    def run():
        x, y, phi = (q0[:, i].copy() for i in range(3))
        fn(
            n, setup.steps, setup.dt, setup.gains.zeta, setup.gains.g, setup.model.L,
            setup.model.r, ref, per(sigma), u_max, max_delay, x, y, phi, fixed["L"],
            fixed["r"], fixed["delay"], fixed["k0"], fixed["k1"], ring, rms, err_max,
        )  # fmt: skip
        return rms, err_max

    run()
    return run, (rms.copy(), err_max.copy())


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
    agree = None
    if len(jax.devices()) == 1:  # the C anchor: one thread, as one device
        import tempfile

        directory = tempfile.mkdtemp()
        fn = build_c(directory, dtype)
        if fn is not None:
            runs["C"], (rms, err_max) = c_study(fn, setup, standard, n, dtype)
            metrics = studies["standard"]().metrics
            agree = max(
                float(np.abs(rms - metrics["rms_error"]).max()),
                float(np.abs(err_max - metrics["max_error"]).max()),
            )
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
        "c_agree": agree,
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
    from experiments.bench.anchor_c import FLAGS

    lines = [
        f"{host()}, vector ISA: {isa()}; Example 3.9 (910 steps of 0.033 s), "
        f"{rows[0]['dtype']}; best of {repeats} interleaved rounds in one process per device "
        "count (the host is shared with other jobs). Scenario-steps/s; *standard*: the study "
        "under `STANDARD_SCENARIOS` (measurement noise, slip, delay, saturation, mismatch, "
        "starts); *noise-free study*: the same without measurement noise and slip; *kernel*: "
        "the law's noise-free rollout of the same starts reduced in the scan (no delay, "
        "saturation or mismatch); *C*: `anchor_noisy.c` (the standard study, its generator "
        "diffwmr's; `cc " + " ".join(FLAGS) + "`), one thread, in the 1-device process; "
        "*C agrees*: the largest difference of its rms and max errors from the study's (m).",
        "",
        "| devices | n | kernel | noise-free study | standard | C | standard / kernel | "
        "standard / noise-free study | standard / C | C agrees |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        k, q, s = (r["rates"][name] for name in ("kernel", "noise-free study", "standard"))
        c = r["rates"].get("C")
        c_cells = ("–", "–", "–") if c is None else (f"{c:.3g}", f"{s / c:.2f}", "")
        agree = "–" if r.get("c_agree") is None else f"{r['c_agree']:.1e}"
        lines.append(
            f"| {r['devices']} | {r['n']} | {k:.3g} | {q:.3g} | {s:.3g} | {c_cells[0]} | "
            f"{s / k:.2f} | {s / q:.2f} | {c_cells[1]} | {agree} |"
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
