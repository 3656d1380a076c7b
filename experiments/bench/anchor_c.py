"""The forward pass against a C kernel of the same rollout (issue 28): ``anchor.c``, built
with the system's C compiler (``cc -O3 -march=native -ffast-math``: GCC vectorises the
scenario loop, ``sin`` from glibc's vector math library, libmvec: 8 float32 or 4 float64
lanes) and called through ctypes, on one thread as the reduced diffwmr loop runs (one kernel,
one thread); the NumPy baseline's law (``rollout.rollout_numpy``), the same numbers to
rounding. Without a C compiler the table says so and the run succeeds. Run:

    python -m experiments.bench.anchor_c [--dtype float64] [--batches 1024 65536]

It writes ``anchor_c.md`` (float32) or ``anchor_c_float64.md`` next to itself.
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._xla import VECTOR_FLAG
from experiments.bench import host, isa, rollout

HERE = Path(__file__).parent
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp-simd")
FLAGS += ("-shared", "-fPIC")


def build(directory, dtype="float32"):
    """Compile anchor.c in ``dtype`` into ``directory``; the loaded library's rollout."""
    library = Path(directory) / f"anchor_{dtype}.so"
    source = HERE / "anchor.c"
    double = ("-DDOUBLE",) if dtype == "float64" else ()
    subprocess.run(["cc", *FLAGS, *double, str(source), "-o", str(library), "-lm"], check=True)
    fn = getattr(ctypes.CDLL(str(library)), "rollout_f64" if double else "rollout_f32")
    real = ctypes.c_double if double else ctypes.c_float
    arrays = np.ctypeslib.ndpointer(np.dtype(dtype), flags="C_CONTIGUOUS")
    fn.argtypes = [ctypes.c_int, ctypes.c_int, *[real] * 3, *[arrays] * 5]
    return fn


def c_rollout(fn, q0, steps=rollout.STEPS, dt=rollout.DT, dtype="float32"):
    """Final poses (n, 3) and ISE (n,) of the C kernel."""
    t = np.arange(steps + 1) * dt
    ref = np.stack(rollout.figure_eight_numpy(t), axis=-1).astype(dtype)
    x, y, phi = (np.ascontiguousarray(q0[:, i], dtype) for i in range(3))
    ise = np.empty_like(x)
    fn(len(x), steps, dt, rollout.ZETA, rollout.G, np.ascontiguousarray(ref), x, y, phi, ise)
    return np.stack([x, y, phi], axis=-1), ise


def compare(batches, dtype="float32", repeats=20):
    """Rows ``(n, diffwmr s, C s, |Δq| max, ISE relative)``: best of ``repeats`` (the host's
    speed moves by tens of percent between seconds: best-of-5 ratios moved 0.7–1.1)."""
    rows = []
    with jax.enable_x64(dtype == "float64"), tempfile.TemporaryDirectory() as directory:
        _, gains = rollout.law()
        gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains)
        reduced = rollout.diffwmr_reduced()
        fn = build(directory, dtype)
        for n in batches:
            q0 = rollout.starts(n).astype(dtype)
            q0_j = jnp.asarray(q0)
            q, ise = jax.block_until_ready(reduced(gains, q0_j))
            q_c, ise_c = c_rollout(fn, q0, dtype=dtype)
            t_j = t_c = np.inf
            for _ in range(repeats):  # interleaved: a load on the machine hits both alike
                t_j = min(t_j, rollout._best_time(lambda: reduced(gains, q0_j), 1))
                t_c = min(t_c, rollout._best_time(lambda: c_rollout(fn, q0, dtype=dtype), 1))
            dq = np.abs(np.asarray(q) - q_c).max()
            rows.append((n, t_j, t_c, dq, np.abs(np.asarray(ise) / ise_c - 1).max()))
    return rows


def table(batches, dtype):
    """The Markdown table (a line saying why there is none without a C compiler)."""
    lines = [
        f"{host()}, vector ISA: {isa()} (XLA: `{VECTOR_FLAG}`); C kernel: cc "
        f"{' '.join(FLAGS)}; {rollout.STEPS} steps, "
        f"{dtype}, reduced rollout (final pose and position ISE), one thread each"
    ]
    if shutil.which("cc") is None:
        return "\n".join(lines + ["", "Skipped: no C compiler (`cc`) on this host."])
    lines += [
        "",
        "| batch | diffwmr (s) | C (s) | diffwmr ÷ C speed | max abs Δq | ISE rel. |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for n, t_j, t_c, dq, dise in compare(batches, dtype):
        lines.append(f"| {n} | {t_j:.4f} | {t_c:.4f} | {t_c / t_j:.2f} | {dq:.1e} | {dise:.1e} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="*", default=[1024, 65536])
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = parser.parse_args(argv)
    text = table(args.batches, args.dtype)
    print(text)
    suffix = "" if args.dtype == "float32" else f"_{args.dtype}"
    (HERE / f"anchor_c{suffix}.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
