"""Rollout benchmarks (issues 8, 14): forward speed, gradient cost (both reverse-mode
adjoints of ``simulate``), backward-pass memory, compile time and the fraction of the
machine's peak, for the book's Example 3.9 law (linear tracking on the figure eight),
float32 (the adjoint table also in float64).

Every speed is reported as a ratio against a baseline run in this same process: the same law
NumPy-vectorised over the batch, and a plain-Python loop. Run:

    python -m experiments.bench.rollout [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import diffwmr as dw
from diffwmr import metrics
from diffwmr.references import FigureEight
from experiments.bench import host as bench_host

STEPS, DT = 1000, 0.033
ZETA, G = 0.9, 85.0


def _best_time(fn, repeats=3):
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best


def starts(n, seed=0):
    rng = np.random.default_rng(seed)
    q0 = np.array([1.1, 0.8, 0.0]) + rng.uniform(-1, 1, (n, 3)) * np.array([0.2, 0.2, 0.5])
    return q0.astype(np.float32)


# --- baselines: the same law, written without diffwmr -----------------------------------


def figure_eight_numpy(t):
    w = 2 * np.pi / 30
    x, y = 1.1 + 0.7 * np.sin(w * t), 0.9 + 0.7 * np.sin(2 * w * t)
    dx, dy = 0.7 * w * np.cos(w * t), 1.4 * w * np.cos(2 * w * t)
    ddx, ddy = -0.7 * w**2 * np.sin(w * t), -2.8 * w**2 * np.sin(2 * w * t)
    v = np.hypot(dx, dy)
    return x, y, np.arctan2(dy, dx), v, (dx * ddy - dy * ddx) / v**2


def rollout_numpy(q0, steps=STEPS, dt=DT, dtype=np.float32):
    """Book 3.9 law vectorised over the batch with NumPy (float32): final poses (n, 3) and
    the ISE of the position error (n,)."""
    x, y, phi = (q0[:, i].astype(dtype) for i in range(3))
    ise = np.zeros_like(x)
    for k in range(steps + 1):
        xr, yr, pr, vr, wr = (dtype(c) for c in figure_eight_numpy(k * dt))
        ise += (xr - x) ** 2 + (yr - y) ** 2
        if k == steps:
            break
        c, s = np.cos(phi), np.sin(phi)
        ex = c * (xr - x) + s * (yr - y)
        ey = -s * (xr - x) + c * (yr - y)
        ep = (pr - phi + np.pi) % (2 * np.pi) - np.pi
        gain = dtype(2 * ZETA) * np.sqrt(wr * wr + dtype(G) * vr * vr)
        v = vr * np.cos(ep) + gain * ex
        w = wr + dtype(G) * vr * ey + gain * ep
        x, y = x + dt * v * c, y + dt * v * s
        phi = (phi + dt * w + np.pi) % (2 * np.pi) - np.pi
    return np.stack([x, y, phi], axis=-1), ise * dtype(dt)


def rollout_python(q0, steps=STEPS, dt=DT):
    """Book 3.9 law in plain Python, one scenario after another (final poses and ISE)."""
    out = []
    for x, y, phi in q0.tolist():
        ise = 0.0
        for k in range(steps + 1):
            xr, yr, pr, vr, wr = (float(c) for c in figure_eight_python(k * dt))
            ise += (xr - x) ** 2 + (yr - y) ** 2
            if k == steps:
                break
            c, s = math.cos(phi), math.sin(phi)
            ex = c * (xr - x) + s * (yr - y)
            ey = -s * (xr - x) + c * (yr - y)
            ep = (pr - phi + math.pi) % (2 * math.pi) - math.pi
            gain = 2 * ZETA * math.sqrt(wr * wr + G * vr * vr)
            v = vr * math.cos(ep) + gain * ex
            w = wr + G * vr * ey + gain * ep
            x, y = x + dt * v * c, y + dt * v * s
            phi = (phi + dt * w + math.pi) % (2 * math.pi) - math.pi
        out.append((x, y, phi, ise * dt))
    return np.array(out)


def figure_eight_python(t):
    w = 2 * math.pi / 30
    dx, dy = 0.7 * w * math.cos(w * t), 1.4 * w * math.cos(2 * w * t)
    ddx, ddy = -0.7 * w**2 * math.sin(w * t), -2.8 * w**2 * math.sin(2 * w * t)
    v = math.hypot(dx, dy)
    return (
        1.1 + 0.7 * math.sin(w * t),
        0.9 + 0.7 * math.sin(2 * w * t),
        math.atan2(dy, dx),
        v,
        (dx * ddy - dy * ddx) / v**2,
    )


# --- diffwmr ----------------------------------------------------------------------------


def law():
    ctrl = dw.controllers.make("linear_tracking")
    return ctrl, ctrl.default_gains._replace(zeta=jnp.float32(ZETA), g=jnp.float32(G))


ISE = metrics.Running(fields=("ise_position",))


def diffwmr_reduced(steps=STEPS, **options):
    """Final poses and position ISE, reduced inside the scan (``accumulate``)."""
    ctrl, _ = law()

    def run(gains, q0):
        s = dw.simulate(
            dw.DiffDrive(), ctrl, gains, q0, FigureEight(), dt=DT, steps=steps,
            accumulate=ISE, **options,
        )  # fmt: skip
        return s.q, s.value.ise_position

    return jax.jit(run)


def diffwmr_rollout(steps=STEPS):
    """The whole trajectory (a :class:`~diffwmr.Rollout`, batch-major)."""
    ctrl, _ = law()
    return jax.jit(
        lambda gains, q0: dw.simulate(dw.DiffDrive(), ctrl, gains, q0, FigureEight(), dt=DT,
                                      steps=steps)[1:]
    )  # fmt: skip


def tracking_cost(steps=STEPS, **options):
    """Mean position ISE over the batch, accumulated inside the scan."""
    run = diffwmr_reduced(steps, **options)
    return lambda gains, q0: jnp.mean(run(gains, q0)[1])


def bench_forward(batches, python_batch):
    _, gains = law()
    reduced, rollout = diffwmr_reduced(), diffwmr_rollout()
    rows = []
    for n in batches:
        q0 = jnp.asarray(starts(n))
        for run in (reduced, rollout):
            jax.block_until_ready(run(gains, q0))
        t_reduced = _best_time(lambda: reduced(gains, q0))
        t_rollout = _best_time(lambda: rollout(gains, q0), repeats=1 if n > 4096 else 3)
        q0_np = starts(n)
        t_np = _best_time(lambda: rollout_numpy(q0_np), repeats=1 if n > 4096 else 3)
        rows.append((n, n * STEPS / t_reduced, n * STEPS / t_rollout, n * STEPS / t_np))
    q0_py = starts(python_batch)
    t_py = _best_time(lambda: rollout_python(q0_py), repeats=1)
    py_rate = python_batch * STEPS / t_py
    # Same law, same numbers: the baselines are checks as well as timings.
    q, ise = reduced(gains, jnp.asarray(q0_py))
    q_np, ise_np = rollout_numpy(q0_py)
    agree = (np.abs(np.asarray(q) - q_np).max(), np.abs(np.asarray(ise) / ise_np - 1).max())
    return rows, py_rate, agree


def bench_gradient(n):
    _, gains = law()
    q0 = jnp.asarray(starts(n))
    cost = tracking_cost()
    forward = jax.jit(cost)
    reverse = jax.jit(jax.value_and_grad(cost))
    recompute = jax.jit(jax.value_and_grad(tracking_cost(adjoint="recompute")))
    fwd_mode = jax.jit(jax.jacfwd(cost))
    fns = (forward, reverse, recompute, fwd_mode)
    return _interleaved(fns, gains, q0)


def _interleaved(fns, *args, rounds=5):
    """Best time of each of ``fns(*args)`` (compiled first), run in turn ``rounds`` times so
    that a load on the shared machine hits them alike."""
    for f in fns:
        jax.block_until_ready(f(*args))
    best = [math.inf] * len(fns)
    for _ in range(rounds):
        for i, f in enumerate(fns):
            start = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[i] = min(best[i], time.perf_counter() - start)
    return best


def rollout_loss(steps, adjoint):
    """A loss of the whole trajectory: mean squared position and command over the batch."""
    ctrl, _ = law()

    def loss(gains, q0):
        r = dw.simulate(dw.DiffDrive(), ctrl, gains, q0, FigureEight(), dt=DT, steps=steps,
                        adjoint=adjoint)  # fmt: skip
        return jnp.mean(r.q[..., :2] ** 2) + jnp.mean(r.u**2)

    return loss


def bench_adjoint(dtype, n, steps, loss):
    """Seconds of the forward pass and of value_and_grad (gains) with each adjoint, for the
    loss of the whole ``Rollout`` or of the accumulated position ISE (``"totals"``)."""
    with jax.enable_x64(dtype == "float64"):
        _, gains = law()
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains)
        q0 = jnp.asarray(starts(n), dtype)
        make = rollout_loss if loss == "Rollout" else (lambda s, a: tracking_cost(s, adjoint=a))
        fns = [jax.jit(make(steps, "autodiff"))]
        fns += [jax.jit(jax.value_and_grad(make(steps, a))) for a in ("autodiff", "recompute")]
        return _interleaved(fns, gains, q0, rounds=2 if n * steps > 10**7 else 5)


def backward_memory(n, steps_list):
    """XLA's temporary + output bytes of value_and_grad of the accumulated cost, per
    scenario-step, for each adjoint and ``checkpoint_every=100``."""
    _, gains = law()
    q0 = jnp.asarray(starts(n))
    rows = []
    for steps in steps_list:
        row = [steps]
        for adjoint, block in (("autodiff", None), ("recompute", None), ("recompute", 100)):
            cost = tracking_cost(steps, adjoint=adjoint, checkpoint_every=block)
            row.append(compiled_memory(jax.value_and_grad(cost), gains, q0))
        rows.append(row)
    return rows


def compiled_memory(fn, *args):
    analysis = jax.jit(fn).lower(*args).compile().memory_analysis()
    return analysis.temp_size_in_bytes + analysis.output_size_in_bytes


def bench_long_horizon(n, steps, block):
    _, gains = law()
    q0 = jnp.asarray(starts(n))
    plain = jax.value_and_grad(tracking_cost(steps=steps))
    blocked = jax.value_and_grad(tracking_cost(steps=steps, checkpoint_every=block))
    mem_plain = compiled_memory(plain, gains, q0)
    mem_blocked = compiled_memory(blocked, gains, q0)
    run = jax.jit(blocked)
    jax.block_until_ready(run(gains, q0))
    return mem_plain, mem_blocked, _best_time(lambda: run(gains, q0), repeats=1)


def bench_compile():
    from diffwmr import book

    jax.clear_caches()
    setup = book.example("3.9")
    start = time.perf_counter()
    jax.block_until_ready(setup.run().q)
    first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(setup.run(gains=setup.gains._replace(g=jnp.asarray(60.0))).q)
    return first, time.perf_counter() - start


def bench_flops(n):
    """XLA's operation count of one scenario-step (one step of the batched rollout body)."""
    ctrl, gains = law()
    model, ref = dw.DiffDrive(), FigureEight()

    def one_step(q, t):
        u, _ = ctrl.step(gains, ctrl.init(gains, q, ref), q, ref, t)
        q = q + DT * model.derivative(q, u)
        return q.at[2].set(dw.wrap_angle(q[2]))

    q0 = jnp.asarray(starts(n))
    compiled = jax.jit(jax.vmap(one_step, in_axes=(0, None))).lower(q0, 1.0).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    run = diffwmr_reduced()
    jax.block_until_ready(run(gains, q0))
    seconds = _best_time(lambda: run(gains, q0))
    return cost.get("flops", 0.0) / n, cost.get("transcendentals", 0.0) / n, n * STEPS / seconds


def peak_flops():
    """Peak float32 FLOP/s of this CPU: cores × clock × AVX-512 lanes × 2 FMA ports × 2."""
    cores = os.cpu_count() or 1
    ghz = 2.6
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    ghz = float(line.split(":")[1]) / 1000
                    break
            f.seek(0)
            lanes = 16 if "avx512f" in f.read() else 8
    except OSError:
        lanes = 8
    return cores * ghz * 1e9 * lanes * 2 * 2, cores, ghz, lanes


def adjoint_table(quick):
    """The issue-14 table: value_and_grad / forward for both adjoints, and the memory."""
    batches = (1, 256) if quick else (1, 1024, 65536)
    steps = 200 if quick else STEPS
    big_rollout_steps = 100  # the whole trajectory of 65536 starts: 2.6 GB a 1000 steps
    lines = [
        f"Reverse mode (issue 14): value_and_grad with respect to the 2 gains over the forward "
        f"pass of the same loss, {steps} steps. *Rollout*: mean squared position and command "
        "of the whole trajectory; *totals*: mean position ISE accumulated in the scan. "
        f"Rows of {batches[-1]} starts with the whole Rollout run {big_rollout_steps} steps "
        "(the trajectory alone is 1.3 GB in float32 at 1000).",
        "",
        "| dtype | batch | loss | steps | forward (s) | autodiff × fwd | recompute × fwd |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for dtype in ("float32", "float64"):
        for n in batches:
            for loss in ("Rollout", "totals"):
                k = big_rollout_steps if loss == "Rollout" and n > 4096 else steps
                t_f, t_a, t_r = bench_adjoint(dtype, n, k, loss)
                lines.append(
                    f"| {dtype} | {n} | {loss} | {k} | {t_f:.4f} | {t_a / t_f:.2f} "
                    f"| {t_r / t_f:.2f} |"
                )
                print(lines[-1], flush=True)
    n_mem = 256 if quick else 1024
    steps_list = (500, 1000) if quick else (1000, 2000, 4000)
    lines += [
        "",
        f"Backward-pass memory (XLA memory analysis: temporaries + outputs of value_and_grad "
        f"of the accumulated cost, {n_mem} starts, float32), bytes per scenario-step:",
        "",
        "| steps | autodiff | recompute | recompute, checkpoint_every=100 |",
        "|---:|---:|---:|---:|",
    ]
    for steps_m, *mem in backward_memory(n_mem, steps_list):
        per = [m / (n_mem * steps_m) for m in mem]
        lines.append(f"| {steps_m} | {per[0]:.1f} | {per[1]:.1f} | {per[2]:.2f} |")
    return lines + [""]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batches (smoke test)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "rollout.md"))
    args = parser.parse_args(argv)
    batches = (1, 256, 2048) if args.quick else (1, 1024, 65536)
    python_batch = 4 if args.quick else 32
    grad_batch = 256 if args.quick else 1024
    long_n, long_steps = (256, 2000) if args.quick else (4096, 10000)

    lines = [
        f"Device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
        f"{bench_host()}; float32; {STEPS} steps of {DT} s (book Example 3.9 law)",
        "",
    ]
    rows, py_rate, agree = bench_forward(batches, python_batch)
    lines += [
        "Scenario-steps/s. *Reduced*: final pose and position ISE accumulated inside the scan "
        "(`simulate(..., accumulate=metrics.Running(fields=('ise_position',)))`), the same "
        "work as the NumPy and plain-Python baselines. *Rollout*: the whole trajectory "
        "returned (`Rollout`, 5 floats per scenario-step written to memory).",
        "",
        "| batch | diffwmr reduced | diffwmr Rollout | NumPy-vectorised | reduced × NumPy "
        "| reduced × plain Python | Rollout × NumPy |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, rate, rollout_rate, np_rate in rows:
        lines.append(
            f"| {n} | {rate:.3g} | {rollout_rate:.3g} | {np_rate:.3g} | {rate / np_rate:.1f} "
            f"| {rate / py_rate:.0f} | {rollout_rate / np_rate:.1f} |"
        )
    lines += [
        "",
        f"Plain Python: {py_rate:.3g} scenario-steps/s ({python_batch} scenarios); "
        f"diffwmr − NumPy: final pose {agree[0]:.1e}, ISE relative {agree[1]:.1e} (float32).",
        "",
    ]

    t_f, t_r, t_rc, t_fm = bench_gradient(grad_batch)
    lines += [
        f"Gradient ({grad_batch} scenarios × {STEPS} steps, 2 gains): forward {t_f:.3f} s, "
        f"value_and_grad (reverse, `adjoint='autodiff'`) {t_r:.3f} s = {t_r / t_f:.2f}× "
        f"forward, (`adjoint='recompute'`) {t_rc:.3f} s = {t_rc / t_f:.2f}× forward, "
        f"jacfwd (forward mode) {t_fm:.3f} s = {t_fm / t_f:.2f}× forward.",
        "",
    ]
    lines += adjoint_table(args.quick)

    mem_plain, mem_blocked, t_long = bench_long_horizon(long_n, long_steps, block=100)
    lines += [
        f"Long horizon ({long_n} scenarios × {long_steps} steps), value_and_grad memory "
        f"(XLA buffer assignment): plain scan {mem_plain / 2**30:.2f} GiB, "
        f"checkpoint_every=100 {mem_blocked / 2**30:.3f} GiB; run {t_long:.2f} s.",
        "",
    ]

    first, second = bench_compile()
    lines += [
        f"Compile: first `book.example('3.9').run()` {first:.2f} s (trace + compile + run); "
        f"with new gains {second * 1e3:.1f} ms (no recompile).",
        "",
    ]

    flops, trans, rate = bench_flops(batches[-1])
    peak, cores, ghz, lanes = peak_flops()
    achieved = flops * rate
    lines += [
        f"Work per scenario-step (XLA cost analysis): {flops:.0f} flops + {trans:.0f} "
        f"transcendentals; at {rate:.3g} scenario-steps/s that is {achieved / 1e9:.2f} "
        f"GFLOP/s of a {peak / 1e9:.0f} GFLOP/s peak ({cores} cores × {ghz:.1f} GHz × "
        f"{lanes} lanes × 2 FMA × 2) = {100 * achieved / peak:.1f} % (counting each "
        "transcendental as one flop understates the work: they cost ~10–20 flops each)."
    ]
    text = "\n".join(lines)
    print(text)
    with open(args.out, "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
