"""A learned law's gradient over the horizon: ``python -m experiments.residual_gradients``.

The residual law (:mod:`diffwmr.controllers.residual`) on Example 3.9's linear law and figure
eight, its output layer drawn small (so every layer has a gradient), ``--starts`` starts in the
standard box (±0.3 m, ±2 rad about the reference's start). For each horizon ``T`` the loss is
the mean integrated squared position error ``(1/T) ∫ |p − p_ref|² dt`` over the starts, and
``‖∂L/∂w‖`` (all ``w``, reverse mode) is measured through the whole horizon and with truncated
back-propagation (``simulate(truncate=W)``). Writes ``DIR/gradient_norm.json``, ``.md`` and
``.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from diffwmr import book
from diffwmr.controllers import make


def gradient_norms(horizons, windows, n_starts, seed=0):
    """``{window: [‖∂L/∂w‖ per horizon]}`` (window ``None``: the whole horizon)."""
    base = book.example("3.9")
    law = make("residual", base="linear_tracking", hidden=(32, 32), seed=seed)
    k_out, k_q = jax.random.split(jax.random.key(seed + 1))
    w = law.default_gains.weights
    n_out = 32 * 2 + 2
    w = w.at[-n_out:].set(0.1 * jax.random.normal(k_out, (n_out,)))
    setup = base._replace(controller=law, gains=law.default_gains._replace(weights=w))
    box = jnp.asarray([0.3, 0.3, 2.0])
    offsets = jax.random.uniform(k_q, (n_starts, 3), minval=-1.0, maxval=1.0)
    q0 = jnp.asarray(base.q0) + box * offsets
    out = {}
    for window in windows:
        norms = []
        for T in horizons:
            steps = int(round(T / base.dt))

            def loss(w, steps=steps, window=window):
                gains = setup.gains._replace(weights=w)
                run = setup._replace(steps=steps).run(gains=gains, q0=q0, truncate=window)
                ref = jax.vmap(lambda t: setup.reference.sample(t).pose[:2])(run.t)
                err = jnp.sum((run.q[..., :2] - ref) ** 2, axis=-1)
                return jnp.mean(err[:, 1:]) if steps else 0.0

            g = jax.jit(jax.grad(loss))(w)
            norms.append(float(jnp.linalg.norm(g)))
        out["whole" if window is None else str(window)] = norms
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/residual_results")
    p.add_argument("--horizons", default="1,2,5,10,20,30", help="seconds")
    p.add_argument("--windows", default="30,100", help="truncation windows (steps)")
    p.add_argument("--starts", type=int, default=64)
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    horizons = [float(h) for h in args.horizons.split(",")]
    windows = [None] + [int(w) for w in args.windows.split(",")]
    tic = time.perf_counter()
    norms = gradient_norms(horizons, windows, args.starts)
    wall = time.perf_counter() - tic
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from diffwmr.files import save_figure, write_atomic
    from diffwmr.plot import _pyplot

    record = {
        "horizons_s": horizons,
        "dt": book.example("3.9").dt,
        "norms": norms,
        "starts": args.starts,
        "wall_s": wall,
    }
    write_atomic(out / "gradient_norm.json", json.dumps(record, indent=1))
    head = "| back-propagation | " + " | ".join(f"T = {h:g} s" for h in horizons) + " |"
    lines = [head, "|---" * (len(horizons) + 1) + "|"]
    for name, row in norms.items():
        label = "whole horizon" if name == "whole" else f"window {name} steps"
        lines.append(f"| {label} | " + " | ".join(f"{v:.3g}" for v in row) + " |")
    write_atomic(out / "gradient_norm.md", "\n".join(lines) + "\n")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, row in norms.items():
        label = "whole horizon" if name == "whole" else f"truncated, {name} steps"
        ax.plot(horizons, row, "o-", label=label)
    ax.set(
        xlabel="horizon T [s]",
        ylabel="‖∂L/∂w‖ (1346 weights)",
        yscale="log",
        title="residual on Example 3.9: gradient norm over the horizon",
    )
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out / "gradient_norm.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
