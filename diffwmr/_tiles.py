"""A batch of rollouts, ``vmap``-ed, and run tile by tile when it is large and reduced — the
one performance trick of the batching, kept apart.

A batched reduced rollout (``simulate(..., accumulate=...)``) is one loop over time whose body
reads and writes each of the step's batch-wide arrays (the pose, ``sin φ``, ``cos φ``, the
accumulators) once per fusion. At 65536 float64 scenarios each array is 512 KiB, more than a
core's L2 cache, and the loop waits on the L3 cache: ≈ 10 % slower a scenario-step than at
1024 (experiments/bench/NOTES.md). Run as tiles of at most :data:`TILE` scenarios one after
the other (``lax.map``), each tile's loop keeps its state in L2.

That needs the loop over tiles to stay a loop of kernels. XLA:CPU compiles a ``while`` loop
whose body touches few bytes into one kernel (``diffwmr._xla``), and by that measure the loop
over tiles is as small as one tile's loop; compiled into one kernel with its inner loop, the
pair ran 8–15 % *slower* than one untiled loop. XLA:CPU does not put a ``sort`` into such a
kernel, so the loop over tiles sorts the pair ``(start, start)`` of its tile's first index
(the same number). Measured on the 3.9 rollout at 65536 starts against the C kernel
(experiments/bench/anchor_c.md): float64 0.86–0.90 → 0.92–0.96 ×, float32 0.92 → 1.00 ×.

A batch split over several devices (a :class:`~jax.sharding.NamedSharding` along the
scenarios, as :func:`diffwmr.scenarios.scenario_sharding` makes) runs its tiles on every
device, each device its own share (``jax.shard_map``): a loop over tiles is sequential, and
XLA's partitioner ran the whole loop on one device (2 devices: half the speed of an untiled
``vmap``, experiments/bench/NOTES.md). The result stays split as the batch was. A batch
traced (under ``jit``) in a process of several devices runs untiled: its split is not known
when it is traced.

The values are each scenario's same arithmetic; XLA fuses a loop of another width apart, so
they may round an ulp away from one untiled ``vmap``'s (the 3.9 rollout: bit for bit).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

TILE = 4096
"""Most scenarios a tile: a step's arrays are then 32 KiB each in float64, and the ≈ 10 a
step reads and writes fit a core's 512 KiB L2 (tiles of 4096 and 8192 ran alike)."""

LANES = 16
"""A tile's size is a multiple of this (AVX-512's float32 lanes): whole vectors."""


def batched(run, static, params, q0, *, reduced, out_axes=0, forward_mode=True):
    """``run(params, q, static)`` (one scenario: a (3,) start ``q`` → a pytree) over the
    leading axes of ``q0`` (..., 3), ``vmap``-ed with ``out_axes``; tile by tile when
    ``reduced`` (no per-step output, every output batched) and the batch has at least two
    tiles' worth of scenarios. ``params`` holds the arrays, ``static`` the hashable rest (the
    tiled program is compiled once per ``run``, ``static`` and shapes).

    Derivatives are the untiled ``vmap``'s, whose backward pass is the faster (tiled, each tile
    stores and re-reads its residuals): by a ``custom_jvp`` rule where ``forward_mode``
    (forward and reverse mode), else by a ``custom_vjp`` rule (for a ``run`` whose adjoint is
    its own ``custom_vjp``: under a ``jvp`` rule its forward pass would be differentiated, not
    run as it is written)."""
    shape = q0.shape[:-1]
    n = math.prod(shape)
    split = _split_over_devices(q0)  # (an uneven split: one untiled vmap, which XLA splits)
    if not reduced or len(shape) == 0 or n < 2 * TILE or split is False:
        return _vmapped_program(run, static, out_axes, len(shape), params, q0)
    q0 = q0.reshape(n, q0.shape[-1])
    if split is None:
        flat = _tiled_program(run, static, forward_mode, params, q0)
    else:  # each device its own share, tile by tile (module docstring)
        flat = _sharded_program(run, static, forward_mode, *split, params, q0)
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), flat)


def _split_over_devices(q0):
    """``(mesh, axes)`` when ``q0`` (..., 3) is a concrete array split over more than one
    device along its first axis only (a :class:`~jax.sharding.NamedSharding`), each device an
    equal share; False when it spans several devices otherwise, or is traced in a process of
    several devices (its split unknown: one untiled vmap, which XLA splits as it is); None on
    one device."""
    if isinstance(q0, jax.core.Tracer):
        return False if jax.device_count() > 1 else None
    sharding = getattr(q0, "sharding", None)
    if sharding is None or len(sharding.device_set) < 2:
        return None
    if not isinstance(sharding, NamedSharding) or q0.ndim != 2:
        return False
    axes, rest = (tuple(sharding.spec) + (None, None))[:2]
    names = axes if isinstance(axes, tuple) else (axes,)
    shares = math.prod(sharding.mesh.shape[a] for a in names) if axes is not None else 1
    even = axes is not None and rest is None and q0.shape[0] % shares == 0
    return (sharding.mesh, axes) if even else False


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _vmapped_program(run, static, out_axes, batch_dims, params, q0):
    """``run`` vmapped over ``batch_dims`` leading axes of ``q0``, jitted: called eagerly, a
    vmap of the jitted rollout is traced again at every call (≈ 2–8 ms, more than 1024
    rollouts of 300 steps take); jitted, once per shape."""

    def one(q):
        return run(params, q, static)

    for _ in range(batch_dims):
        one = jax.vmap(one, out_axes=out_axes)
    return one(q0)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _tiled_program(run, static, forward_mode, params, q0):
    return (_tiled if forward_mode else _tiled_reverse)((run, static), params, q0)


@partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _sharded_program(run, static, forward_mode, mesh, axes, params, q0):
    tiled = partial(_tiled if forward_mode else _tiled_reverse, (run, static))
    split = jax.shard_map(
        tiled, mesh=mesh, in_specs=(P(), P(axes)), out_specs=P(axes), check_vma=False
    )
    return split(params, q0)


def tile_size(n):
    """``(tiles, size)``: the fewest tiles of at most :data:`TILE` (rounded up to
    :data:`LANES`) that hold ``n`` scenarios."""
    tiles = -(-n // TILE)
    size = -(-n // tiles)
    return tiles, -(-size // LANES) * LANES


def _vmapped(bound, params, q0):
    run, static = bound
    return jax.vmap(lambda q: run(params, q, static))(q0)


def _tiled_values(bound, params, q0):
    n = q0.shape[0]
    tiles, size = tile_size(n)
    padded = jnp.concatenate([q0, jnp.broadcast_to(q0[:1], (tiles * size - n, q0.shape[1]))])

    def tile(i):
        start = jnp.sort(jnp.stack([i * size, i * size]))[0]  # the kept loop (module docstring)
        return _vmapped(bound, params, lax.dynamic_slice_in_dim(padded, start, size))

    out = lax.map(tile, jnp.arange(tiles))
    return jax.tree_util.tree_map(lambda x: x.reshape((tiles * size,) + x.shape[2:])[:n], out)


_tiled = jax.custom_jvp(_tiled_values, nondiff_argnums=(0,))
_tiled_reverse = jax.custom_vjp(_tiled_values, nondiff_argnums=(0,))


def _tiled_jvp(bound, primals, tangents):
    """The untiled ``vmap``'s ``jvp`` in the inputs that have a tangent (the others held, so
    that the program is the one ``jvp`` of the untiled ``vmap`` would be)."""
    leaves, tree = jax.tree_util.tree_flatten(primals)
    dleaves = jax.tree_util.tree_leaves(tangents, is_leaf=_is_zero)
    moving = [i for i, d in enumerate(dleaves) if not _is_zero(d)]

    def of_moving(*xs):
        full = list(leaves)
        for i, x in zip(moving, xs):
            full[i] = x
        return _vmapped(bound, *jax.tree_util.tree_unflatten(tree, full))

    return jax.jvp(of_moving, [leaves[i] for i in moving], [dleaves[i] for i in moving])


_tiled.defjvp(_tiled_jvp, symbolic_zeros=True)
_tiled_reverse.defvjp(
    lambda bound, params, q0: jax.vjp(partial(_vmapped, bound), params, q0),
    lambda bound, pullback, cotangent: pullback(cotangent),
)


def _is_zero(t):
    return isinstance(t, jax.custom_derivatives.SymbolicZero)
