"""Large reduced batches run tile by tile (diffwmr._tiles, issue 28): the values those of one
untiled vmap to rounding, the derivatives that vmap's bit for bit, and the program the one the
module describes (the loop over tiles kept a loop of kernels, each tile's loop one kernel)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import _tiles
from diffwmr.controllers import make
from diffwmr.references import FigureEight
from diffwmr.running import Running

CTRL = make("linear_tracking")
ACC = Running(fields=("ise_position", "late_error"), settle_time=0.3)
N = 2 * _tiles.TILE + 8  # three tiles, the last one padded


def reduced(gains, q0, adjoint="autodiff"):
    s = dw.simulate(dw.DiffDrive(), CTRL, gains, q0, FigureEight(), dt=0.05, steps=12,
                    accumulate=ACC, adjoint=adjoint)  # fmt: skip
    return s.q, s.value


def starts(n):
    k = jnp.arange(n, dtype=float)
    x, y, phi = 1.1 + 0.2 * jnp.sin(k), 0.8 + 0.2 * jnp.cos(1.7 * k), 0.5 * jnp.sin(3.1 * k)
    return jnp.stack([x, y, phi], -1)


def untiled(gains, q0, adjoint="autodiff"):
    """The same batch as one vmap: one (3,) start a call, never tiled."""
    return jax.vmap(lambda q: reduced(gains, q, adjoint))(q0)


def test_tile_sizes_are_the_fewest_tiles_in_whole_vectors():
    assert _tiles.tile_size(2 * _tiles.TILE) == (2, _tiles.TILE)
    assert _tiles.tile_size(N) == (3, 2736)  # ⌈8200 / 3⌉ = 2734, up to a multiple of 16
    assert _tiles.tile_size(65536) == (16, 4096)
    for n in (8192, 8193, 9999, 65536, 100001):
        tiles, size = _tiles.tile_size(n)
        assert size % _tiles.LANES == 0 and size <= _tiles.TILE and (tiles - 1) * size < n
        assert tiles * size >= n


def test_a_tiled_batch_is_the_untiled_vmap_to_rounding():
    """The same arithmetic a scenario; XLA fuses a loop of another width apart, so the
    rounding moves by an ulp at most (the 3.9 rollout of experiments/bench: bit for bit)."""
    gains, q0 = CTRL.default_gains, starts(N)
    got, want = jax.jit(reduced)(gains, q0), jax.jit(untiled)(gains, q0)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert a.shape == b.shape and a.shape[0] == N
        np.testing.assert_allclose(a, b, rtol=5e-16, atol=1e-300)
    # leading axes of any shape, flattened into the tiles and restored
    grid = jax.jit(reduced)(gains, q0[:8192].reshape(2, 4096, 3))
    np.testing.assert_array_equal(grid[0].reshape(8192, 3), jax.jit(reduced)(gains, q0[:8192])[0])


def test_the_loop_over_tiles_stays_a_loop_of_kernels():
    """Each tile's loop is compiled as one kernel (``xla_cpu_small_call``), the loop over
    tiles is not (compiled into one kernel with its inner loop, the pair ran ≈ 10 % slower)."""
    hlo = jax.jit(reduced).lower(CTRL.default_gains, starts(N)).compile().as_text()
    assert hlo.count(" while(") == 2
    small = [line for line in hlo.splitlines() if "xla_cpu_small_call" in line]
    assert len(small) == 1 and re.search(r"f64\[2736\]", small[0])


@pytest.mark.parametrize("adjoint", ["autodiff", "recompute"])
def test_a_tiled_batch_has_the_untiled_vmaps_gradient(adjoint):
    q0 = starts(N)

    def cost(run):
        return lambda gains, q0: jnp.mean(run(gains, q0, adjoint)[1].ise_position)

    grads = [jax.jit(jax.grad(cost(run), argnums=(0, 1)))(CTRL.default_gains, q0)
             for run in (reduced, untiled)]  # fmt: skip
    for a, b in zip(*(jax.tree_util.tree_leaves(g) for g in grads)):
        np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(grads[0][1]).max()) > 0  # the starts' gradient flows, too


def test_forward_mode_through_a_tiled_batch_is_the_untiled_vmaps():
    gains, q0 = CTRL.default_gains, starts(N)
    tangent = jax.tree_util.tree_map(jnp.ones_like, gains)

    def along(run):
        return jax.jit(lambda g: jax.jvp(lambda g: run(g, q0)[1].late_error, (g,), (tangent,)))

    (value, slope), (value0, slope0) = along(reduced)(gains), along(untiled)(gains)
    np.testing.assert_array_equal(value, value0)
    np.testing.assert_array_equal(slope, slope0)
    assert float(jnp.abs(slope).max()) > 0


def test_a_vmap_over_gains_of_a_tiled_batch_is_a_loop_over_them():
    gains = CTRL.default_gains
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, 1.3 * x]), gains)
    q0 = starts(N)
    both = jax.jit(jax.vmap(lambda g: reduced(g, q0)))(stacked)
    for i in range(2):
        one = jax.jit(reduced)(jax.tree_util.tree_map(lambda x: x[i], stacked), q0)
        for a, b in zip(jax.tree_util.tree_leaves(both), jax.tree_util.tree_leaves(one)):
            np.testing.assert_allclose(a[i], b, rtol=5e-16, atol=1e-300)


def test_a_tiled_batch_run_eagerly_compiles_once():
    """Called outside ``jit`` with new gains and starts, the tiled program is not compiled
    again (it was, once per call, while it closed over a fresh function)."""
    q0 = starts(N)
    reduced(CTRL.default_gains, q0)
    size = _tiles._tiled_program._cache_size()
    again = reduced(CTRL.default_gains._replace(g=CTRL.default_gains.g * 1.1), q0 + 0.01)
    assert _tiles._tiled_program._cache_size() == size
    assert jnp.all(jnp.isfinite(again[1].ise_position))
