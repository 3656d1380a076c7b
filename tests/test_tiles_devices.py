"""A tiled batch split over several devices runs its tiles on each of them (diffwmr._tiles,
issue 42): the result stays split, with the untiled vmap's values and gradient; traced, it
runs as one untiled vmap, never as one device's loop of tiles. In a process
of two CPU devices (``--xla_force_host_platform_device_count=2``), or in this one if it has
several already."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    import diffwmr as dw
    from diffwmr import _tiles
    from diffwmr.controllers import make
    from diffwmr.references import FigureEight
    from diffwmr.running import Running
    from diffwmr.scenarios import scenario_sharding

    assert jax.device_count() >= 2, jax.devices()
    ctrl, acc = make("linear_tracking"), Running(fields=("ise_position",))
    n = 2 * _tiles.TILE + 2 * jax.device_count()  # more than two tiles, split evenly
    k = jnp.arange(n, dtype=float)
    q0 = jnp.stack([1.1 + 0.2 * jnp.sin(k), 0.8 + 0.2 * jnp.cos(1.7 * k), jnp.sin(k)], -1)
    q0 = jax.device_put(q0, scenario_sharding())

    def cost(gains, q):
        s = dw.simulate(dw.DiffDrive(), ctrl, gains, q, FigureEight(), dt=0.05, steps=8,
                        accumulate=acc)
        return s.q, s.value.ise_position

    gains = ctrl.default_gains
    q, ise = cost(gains, q0)
    assert len(q.sharding.device_set) == jax.device_count(), q.sharding
    assert _tiles._sharded_program._cache_size() == 1  # each device tiled its own share
    q_ref, ise_ref = jax.jit(jax.vmap(lambda q: cost(gains, q)))(q0)
    np.testing.assert_allclose(q, q_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ise, ise_ref, rtol=1e-12)
    total = lambda f: lambda g: jnp.sum(f(g)[1])
    grad = jax.grad(total(lambda g: cost(g, q0)))(gains)
    grad_ref = jax.grad(total(lambda g: jax.vmap(lambda q: cost(g, q))(q0)))(gains)
    for a, b in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(grad_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-10)
    # traced, its split unknown: one untiled vmap, which XLA splits (never one device's tiles)
    q_jit, _ = jax.jit(lambda q: cost(gains, q))(q0)
    np.testing.assert_allclose(q_jit, q_ref, rtol=1e-12, atol=1e-12)
    assert _tiles._tiled_program._cache_size() == 0
    print("ok")
    """
)


def test_a_batch_split_over_devices_is_tiled_on_each_and_stays_split():
    if jax.device_count() >= 2:
        exec(compile(SCRIPT, "tiles_devices", "exec"), {})
        return
    flags = os.environ.get("DIFFWMR_TEST_XLA_FLAGS", "")
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        JAX_ENABLE_X64="1",
        XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=2",
    )
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stdout + done.stderr
