"""The forward pass against a C kernel of the same rollout (issue 28): ``anchor.c``, built
with the system's C compiler (``cc -O3 -march=native -ffast-math``: GCC vectorises the
scenario loop, ``sinf`` from glibc's vector math library, libmvec, 8 float32 lanes) and
called through ctypes, on one thread as the reduced diffwmr loop runs (one kernel, one
thread); the NumPy baseline's law (``rollout.rollout_numpy``), the same numbers to rounding.
Run:

    python -m experiments.bench.anchor_c [--batches 1024 65536]
"""

from __future__ import annotations

import argparse
import ctypes
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import rollout

FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp-simd")
FLAGS += ("-shared", "-fPIC")


def build(directory):
    """Compile anchor.c into ``directory``; the loaded library's ``rollout_f32``."""
    library = Path(directory) / "anchor.so"
    source = Path(__file__).with_name("anchor.c")
    subprocess.run(["cc", *FLAGS, str(source), "-o", str(library), "-lm"], check=True)
    fn = ctypes.CDLL(str(library)).rollout_f32
    floats = np.ctypeslib.ndpointer(np.float32, flags="C_CONTIGUOUS")
    fn.argtypes = [ctypes.c_int, ctypes.c_int, *[ctypes.c_float] * 3, *[floats] * 5]
    return fn


def c_rollout(fn, q0, steps=rollout.STEPS, dt=rollout.DT):
    """Final poses (n, 3) and ISE (n,) of the C kernel."""
    t = np.arange(steps + 1) * dt
    ref = np.stack(rollout.figure_eight_numpy(t), axis=-1).astype(np.float32)
    x, y, phi = (np.ascontiguousarray(q0[:, i], np.float32) for i in range(3))
    ise = np.empty_like(x)
    fn(len(x), steps, dt, rollout.ZETA, rollout.G, np.ascontiguousarray(ref), x, y, phi, ise)
    return np.stack([x, y, phi], axis=-1), ise


def compare(batches, repeats=5):
    """Rows ``(n, diffwmr s, C s, |Δq| max, ISE relative)``: best of ``repeats``."""
    _, gains = rollout.law()
    reduced = rollout.diffwmr_reduced()
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        fn = build(directory)
        for n in batches:
            q0 = rollout.starts(n)
            q0_j = jnp.asarray(q0)
            q, ise = jax.block_until_ready(reduced(gains, q0_j))
            q_c, ise_c = c_rollout(fn, q0)
            t_j = t_c = np.inf
            for _ in range(repeats):  # interleaved: a load on the machine hits both alike
                t_j = min(t_j, rollout._best_time(lambda: reduced(gains, q0_j), 1))
                t_c = min(t_c, rollout._best_time(lambda: c_rollout(fn, q0), 1))
            dq = np.abs(np.asarray(q) - q_c).max()
            rows.append((n, t_j, t_c, dq, np.abs(np.asarray(ise) / ise_c - 1).max()))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="*", default=[1024, 65536])
    args = parser.parse_args(argv)
    print(f"C kernel: cc {' '.join(FLAGS)}; {rollout.STEPS} steps, float32, reduced rollout")
    print("\n| batch | diffwmr (s) | C (s) | diffwmr ÷ C speed | max abs Δq | ISE rel. |")
    print("|---:|---:|---:|---:|---:|---:|")
    for n, t_j, t_c, dq, dise in compare(args.batches):
        print(f"| {n} | {t_j:.4f} | {t_c:.4f} | {t_c / t_j:.2f} | {dq:.1e} | {dise:.1e} |")


if __name__ == "__main__":
    main()
