"""Benchmark of :func:`diffwmr.montecarlo.run` (python -m experiments.bench.montecarlo).

1. Throughput: scenario-steps per second of the Monte Carlo study of Example 3.9 (linear
   tracking law, 910 Euler steps) against a NumPy implementation of the same study written
   here — the same law, the same scenarios (starts, track-width/wheel-radius mismatch through
   the wheels, actuator delay, saturation; drawn once by :func:`diffwmr.scenarios.sample`),
   vectorised over scenarios with a Python loop over time. Both run in this process on the
   same CPU; the NumPy metrics are checked against diffwmr's.
2. Memory: peak resident memory of a fresh process as n grows, for what ``diffwmr
   montecarlo`` does — the study with its results on disk (``store``) and its checkpoint,
   the summary, ``metrics.npz`` and the plots — and for a study in memory (``run`` and its
   summary; 50 bytes per scenario: six float64 metrics and two bool flags), chunked
   (``chunk_size=8192``) and, up to 10⁵, in one chunk.
3. Several processes: the same study in 1 process with 2 CPU devices and in 2 processes
   with 1 device each, joined by ``jax.distributed`` (gloo collectives over localhost).

Writes the markdown tables to experiments/bench/montecarlo.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.bench import host as bench_host

SPEC_ARGS = dict(
    q0_box=(0.3, 0.3, 1.0),
    mismatch={"L": 0.1, "r": 0.05},
    delay=(0, 4),
)
U_MAX = (0.8, 8.0)


def _study(n, chunk_size):
    import diffwmr as dw
    from diffwmr import book
    from diffwmr.metrics import Criteria
    from diffwmr.scenarios import ScenarioSpec

    setup = book.example("3.9")
    spec = ScenarioSpec(**SPEC_ARGS, actuator=dw.Actuator(u_max=U_MAX))
    return setup, spec, Criteria(tolerance=0.02, settle_time=5.0, bound=2.0)


def numpy_study(q0, L_nom, r_nom, L, r, delay, max_delay, steps, dt, zeta, g, u_max):
    """The same study in NumPy: (n,) arrays of scenario parameters → rms and max error."""
    n = q0.shape[0]
    t = np.arange(steps + 1) * dt
    w = 2 * np.pi / 30.0
    xr, yr = 1.1 + 0.7 * np.sin(w * t), 0.9 + 0.7 * np.sin(2 * w * t)
    dx, dy = 0.7 * w * np.cos(w * t), 1.4 * w * np.cos(2 * w * t)
    ddx, ddy = -0.7 * w * w * np.sin(w * t), -2.8 * w * w * np.sin(2 * w * t)
    v_ref, phi_ref = np.hypot(dx, dy), np.arctan2(dy, dx)
    w_ref = (dx * ddy - dy * ddx) / (dx * dx + dy * dy)
    wrap = lambda a: np.mod(a + np.pi, 2 * np.pi) - np.pi
    q = q0.copy()
    queue = np.zeros((n, max_delay + 1, 2))
    rows = np.arange(n)
    scale = r / r_nom
    err2 = np.zeros(n)
    err_max = np.zeros(n)
    for k in range(steps + 1):
        ex_w, ey_w = xr[k] - q[:, 0], yr[k] - q[:, 1]
        e_pos = np.hypot(ex_w, ey_w)
        err2 += e_pos**2
        err_max = np.maximum(err_max, e_pos)
        if k == steps:
            break
        c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
        ex, ey, ephi = c * ex_w + s * ey_w, -s * ex_w + c * ey_w, wrap(phi_ref[k] - q[:, 2])
        K = 2 * zeta * np.sqrt(w_ref[k] ** 2 + g * v_ref[k] ** 2)
        v = v_ref[k] * np.cos(ephi) + K * ex
        om = w_ref[k] + g * v_ref[k] * ey + K * ephi
        queue[:, 1:] = queue[:, :-1].copy()
        queue[:, 0, 0], queue[:, 0, 1] = v, om
        u = queue[rows, delay]
        v, om = np.clip(u[:, 0], -u_max[0], u_max[0]), np.clip(u[:, 1], -u_max[1], u_max[1])
        v_r, v_l = scale * (v + 0.5 * om * L_nom), scale * (v - 0.5 * om * L_nom)
        v_p, om_p = 0.5 * (v_r + v_l), (v_r - v_l) / L
        q = q + dt * np.stack([v_p * np.cos(q[:, 2]), v_p * np.sin(q[:, 2]), om_p], axis=1)
        q[:, 2] = wrap(q[:, 2])
    return np.sqrt(err2 / (steps + 1)), err_max


def throughput(n, repeats):
    import jax

    from diffwmr import montecarlo as mc
    from diffwmr.scenarios import sample

    setup, spec, crit = _study(n, 8192)
    steps = setup.steps
    study = mc.Study(setup, spec, n, 0, crit, 8192, None)
    result = study()  # compiles
    first = result.seconds
    jax_s = min(study().seconds for _ in range(repeats))
    one_device = mc.Study(setup, spec, n, 0, crit, 8192, jax.devices()[:1])
    one_device()
    jax_one_s = min(one_device().seconds for _ in range(repeats))

    s = jax.device_get(sample(spec, setup, 0, n))
    args = dict(
        q0=np.asarray(s.q0, float),
        L_nom=setup.model.L,
        r_nom=setup.model.r,
        L=np.asarray(s.model.plant.L, float),
        r=np.asarray(s.model.plant.r, float),
        delay=np.asarray(s.actuator.delay.steps),
        max_delay=SPEC_ARGS["delay"][1],
        steps=steps,
        dt=setup.dt,
        zeta=setup.gains.zeta,
        g=setup.gains.g,
        u_max=U_MAX,
    )
    np_s = []
    for _ in range(repeats):
        tic = time.perf_counter()
        rms, emax = numpy_study(**args)
        np_s.append(time.perf_counter() - tic)
    agree = max(
        np.abs(rms - result.metrics["rms_error"]).max(),
        np.abs(emax - result.metrics["max_error"]).max(),
    )
    return dict(
        n=n,
        steps=steps,
        jax_s=jax_s,
        jax_one_s=jax_one_s,
        jax_first_s=first,
        numpy_s=min(np_s),
        jax_rate=n * steps / jax_s,
        jax_one_rate=n * steps / jax_one_s,
        numpy_rate=n * steps / min(np_s),
        max_abs_metric_diff=float(agree),
        success_rate=float(result.success.mean()),
    )


def memory_child(n, chunk_size, where):
    """Run in this (fresh) process the steps of ``diffwmr montecarlo`` on the benchmark's
    study — the study with its checkpoint, the summary, ``metrics.npz``, the plots — with the
    per-scenario results on disk (``where="disk"``: in anonymous files, as the command keeps
    them) or in memory (``"memory"``), and print its peak RSS."""
    import tempfile

    from diffwmr import montecarlo as mc
    from diffwmr.files import save_npz, write_json

    setup, spec, crit = _study(n, chunk_size)
    tic = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        out = Path(out)
        store = out if where == "disk" else None
        study = mc.Study(setup, spec, n, 0, crit, chunk_size, None, store=store)
        result = study(checkpoint=out / "checkpoint")
        arrays = dict(success=result.success, diverged=result.diverged, **result.metrics)
        save_npz(out / "metrics.npz", index=range(n), **arrays)
        write_json(out / "summary.json", result.summary())
        mc.plot_study(result, setup, spec, out)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(dict(n=n, where=where, peak_mib=peak_mib, s=time.perf_counter() - tic)))


def distributed_child(rank, n_processes, port, n, repeats):
    """One process of the several-process throughput run: print the best study time."""
    import argparse as ap

    from diffwmr import distributed

    distributed.initialize(
        ap.Namespace(coordinator=f"127.0.0.1:{port}", num_processes=n_processes, process_id=rank)
    )
    import jax

    from diffwmr import montecarlo as mc

    setup, spec, crit = _study(n, 8192)
    study = mc.Study(setup, spec, n, 0, crit, 8192, None)
    first = study().seconds  # compiles
    best = min(study().seconds for _ in range(repeats))
    print(
        json.dumps(
            dict(rank=rank, devices=jax.device_count(), s=best, first_s=first, steps=setup.steps)
        )
    )


def distributed_runs(n, repeats):
    """``{(processes, devices each): child result}`` for 1 × 2 and 2 × 1."""
    import socket

    root = Path(__file__).resolve().parents[2]
    out = {}
    for n_processes, devices in ((1, 2), (2, 1)):
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        env = dict(
            os.environ,
            PYTHONPATH=str(root),
            DIFFWMR_XLA_FLAGS="0",
            XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        )
        children = [
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "experiments.bench.montecarlo",
                    "--child-distributed",
                    str(rank),
                    str(n_processes),
                    str(port),
                    str(n),
                    str(repeats),
                ],
                stdout=subprocess.PIPE,
                text=True,
                cwd=root,
                env=env,
            )
            for rank in range(n_processes)
        ]
        results = [
            json.loads(c.communicate(timeout=1800)[0].strip().splitlines()[-1]) for c in children
        ]
        out[n_processes, devices] = max(results, key=lambda r: r["s"])
    return out


def memory(n, chunk_size, where, repeats):
    """The median peak RSS (MiB) of ``repeats`` fresh processes running :func:`memory_child`
    (a process's peak varies by tens of MiB with how its compiles overlap), and the range."""
    runs = []
    for _ in range(repeats):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "experiments.bench.montecarlo",
                "--child",
                str(n),
                str(chunk_size),
                where,
            ],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parents[2],
            env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2])),
        )
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    peaks = sorted(r["peak_mib"] for r in runs)
    return dict(
        n=n,
        peak_mib=float(np.median(peaks)),
        low=peaks[0],
        high=peaks[-1],
        s=float(np.median([r["s"] for r in runs])),
    )


def _mib(figure):
    return f"{figure['peak_mib']:.0f} [{figure['low']:.0f}–{figure['high']:.0f}]"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20_000, help="scenarios of the throughput study")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--memory-n", type=int, nargs="*", default=[100_000, 1_000_000])
    p.add_argument(
        "--memory-repeats",
        type=int,
        default=3,
        help="fresh processes per memory figure (the median is reported)",
    )
    p.add_argument(
        "--distributed-n", type=int, default=20_000, help="scenarios of the several-process run"
    )
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    p.add_argument("--child-distributed", type=int, nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        n, chunk, where = args.child
        return memory_child(int(n), int(chunk), where)
    if args.child_distributed:
        return distributed_child(*args.child_distributed)
    import diffwmr

    diffwmr.use_every_core()  # as the diffwmr command does (before JAX starts)
    import jax

    tp = throughput(args.n, args.repeats)
    repeats = args.memory_repeats
    mem = [
        (
            memory(n, 8192, "disk", repeats),
            memory(n, 8192, "memory", repeats),
            memory(n, n, "memory", repeats) if n <= 100_000 else None,
        )
        for n in args.memory_n
    ]
    runs = distributed_runs(args.distributed_n, args.repeats)
    one, two = runs[1, 2], runs[2, 1]
    rate = lambda r: args.distributed_n * r["steps"] / r["s"]
    host = bench_host()
    lines = [
        "# Monte Carlo benchmark (`python -m experiments.bench.montecarlo`)",
        "",
        f"Device: {jax.devices()[0].device_kind} ({host}), jax {jax.__version__}, float32.",
        f"Study: Example 3.9 (linear tracking, {tp['steps']} Euler steps), {tp['n']} scenarios "
        f"(start box ±0.3 m/±1 rad, L ±10 %, r ±5 %, delay 0–4 steps, |v| ≤ {U_MAX[0]}, "
        f"|ω| ≤ {U_MAX[1]}); success rate {tp['success_rate']:.3f}.",
        "",
        "| implementation | time (s) | scenario-steps/s | ratio |",
        "|---|---:|---:|---:|",
        f"| NumPy, vectorised over scenarios | {tp['numpy_s']:.2f} | "
        f"{tp['numpy_rate']:.3g} | 1.0 |",
        f"| diffwmr.montecarlo.run (jit, chunks of 8192), 1 CPU device | {tp['jax_one_s']:.2f} | "
        f"{tp['jax_one_rate']:.3g} | {tp['jax_one_rate'] / tp['numpy_rate']:.1f} |",
        f"| diffwmr.montecarlo.run (jit, chunks of 8192), sharded over {jax.device_count()} "
        f"CPU devices (the `diffwmr` command's default) | {tp['jax_s']:.2f} | "
        f"{tp['jax_rate']:.3g} | {tp['jax_rate'] / tp['numpy_rate']:.1f} |",
        "",
        f"First call including compilation: {tp['jax_first_s']:.2f} s. Largest difference of "
        f"the per-scenario rms/max errors between the two: {tp['max_abs_metric_diff']:.2e} m "
        "(float32 against float64).",
        "",
        f"Peak resident memory of a fresh process (MiB, the median of {repeats} processes, their "
        "range in brackets) running what `diffwmr montecarlo` does — the study with its "
        "checkpoint, the summary, `metrics.npz` and the plots — with the per-scenario results "
        "on disk (anonymous files, as the command keeps them) or in memory (50 B a scenario):",
        "",
        "| scenarios | on disk (chunks of 8192) | in memory (chunks of 8192) | in memory, one "
        "chunk | result arrays | time on disk, all steps (s) |",
        "|---:|---:|---:|---:|---:|---:|",
        *(
            f"| {d['n']} | {_mib(d)} | {_mib(c)} | {'–' if u is None else _mib(u)} | "
            f"{d['n'] * 50 / 2**20:.0f} | {d['s']:.1f} |"
            for d, c, u in mem
        ),
        "",
        f"Several processes ({args.distributed_n} scenarios, chunks of 8192, float32, best of "
        f"{args.repeats} after the compiling call; jax.distributed with gloo over localhost):",
        "",
        "| processes × devices | time (s) | scenario-steps/s | overhead |",
        "|---|---:|---:|---:|",
        f"| 1 × 2 | {one['s']:.2f} | {rate(one):.3g} | – |",
        f"| 2 × 1 | {two['s']:.2f} | {rate(two):.3g} | {two['s'] / one['s'] - 1:+.0%} |",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    (Path(__file__).parent / "montecarlo.md").write_text(text)


if __name__ == "__main__":
    main()
