"""The rollout's scan and its reverse-mode adjoints (``simulate(..., adjoint=...)``).

``scan(body, params, carry, steps, adjoint=..., block=...)`` runs ``body(params, carry, k)
-> (carry, y)`` for ``k = 0 … steps−1`` and returns the final carry and the stacked ``y``.

- ``"autodiff"``: a ``lax.scan`` of the step under ``jax.checkpoint``; JAX differentiates
  it in either mode. Its reverse mode stores each step's carry and recomputes the step in the
  backward loop: storing every intermediate of every step (the plain scan's residuals, ≈ 20
  ``[steps, B]`` arrays for the Example 3.9 law) made its value_and_grad ≈ 20× the forward
  pass at 1024 starts, written and read back one leaf at a time; rematerialised ≈ 3.5×
  (experiments/bench/NOTES.md, issue 28). Forward mode is unaffected.
- ``"recompute"``: a ``jax.custom_vjp`` whose forward pass stores only the carry of each
  step and whose backward pass is its own reverse ``lax.scan``: step ``k`` is recomputed from
  its stored carry and its ``jax.vjp`` applied to the carry's cotangent (the discrete adjoint
  of the rollout, as exact as autodiff). Memory O(steps × carry); the backward loop is one
  step's forward and backward pass, as small a loop as the forward one. Only the inputs that
  are differentiated get a cotangent (``symbolic_zeros``). Forward mode (``jax.jvp``,
  ``jacfwd``) cannot go through a ``custom_vjp``.

``block`` (``simulate(..., checkpoint_every=...)``) keeps long horizons flat: ``"autodiff"``
rematerialises blocks of ``block`` steps (``jax.checkpoint``); ``"recompute"`` stores the
carry only at the start of each block and recomputes a block's carries before running its
backward loop — memory O(steps/block + block) carries.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

ADJOINTS = ("autodiff", "recompute")


def scan(body, params, carry, steps, *, adjoint, block):
    """``(final carry, stacked outputs)`` of ``body`` over ``k = 0 … steps−1``; see the
    module docstring for ``adjoint`` and ``block``."""
    if adjoint == "autodiff":
        return _blocked_scan(partial(body, params), carry, steps, block)
    return _recompute(
        body, params, carry, steps, None if block is None or block >= steps else block
    )


def _blocked_scan(body, carry, steps, block):
    """``lax.scan`` of ``body(carry, k)``, each step rematerialised (``jax.checkpoint``); with
    ``block``, an outer scan over blocks of ``block`` steps whose inner scans are
    rematerialised as a whole."""
    if block is None or block >= steps:
        return jax.lax.scan(jax.checkpoint(body, prevent_cse=False), carry, jnp.arange(steps))
    n_blocks, tail = divmod(steps, block)

    @jax.checkpoint
    def run_block(carry, ks):
        return jax.lax.scan(body, carry, ks)

    ks = jnp.arange(n_blocks * block).reshape(n_blocks, block)
    carry, ys = jax.lax.scan(run_block, carry, ks)
    ys = jax.tree_util.tree_map(lambda y: y.reshape(n_blocks * block, *y.shape[2:]), ys)
    if tail:
        carry, ys_tail = jax.lax.scan(body, carry, jnp.arange(n_blocks * block, steps))
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
    return carry, ys


def _is_inexact(x):
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _is_symbolic_zero(x):
    return isinstance(x, jax.custom_derivatives.SymbolicZero)


def _dense(ct):
    """A cotangent with its symbolic zeros made arrays."""
    return jnp.zeros(ct.shape, ct.dtype) if _is_symbolic_zero(ct) else ct


def _recompute(body, params, carry, steps, block):
    """The ``"recompute"`` adjoint. The custom_vjp takes flat lists of leaves, so that the
    pytrees' own classes never see ``CustomVJPPrimal`` records."""
    p_leaves, p_def = jax.tree_util.tree_flatten(params)
    p_leaves = [x if isinstance(x, jax.Array) else jnp.asarray(x) for x in p_leaves]
    c_leaves, c_def = jax.tree_util.tree_flatten(carry)
    c_float = [_is_inexact(x) for x in c_leaves]
    n_blocks, tail = (1, 0) if block is None else divmod(steps, block)

    def step(p, c, k):
        """One step on flat leaves: ``(next carry leaves, y)``."""
        c_next, y = body(p_def.unflatten(p), c_def.unflatten(c), k)
        return jax.tree_util.tree_leaves(c_next), y

    def forward(p, c, ks, keep):
        """Run ``ks``; with ``keep``, also stack the carry each step starts from."""

        def one(c, k):
            c_next, y = step(p, c, k)
            return c_next, ((c, y) if keep else y)

        return jax.lax.scan(one, c, ks)

    def blocks(p, c, keep):
        """All steps: the final carry, the outputs and (``keep``) the carries each block —
        or, unblocked, each step — starts from."""
        if block is None:
            c, out = forward(p, c, jnp.arange(steps), keep)
            return (c, out[1], out[0]) if keep else (c, out, None)

        def one(c, ks):
            c_next, ys = forward(p, c, ks, False)
            return c_next, ((c, ys) if keep else ys)

        ks = jnp.arange(n_blocks * block).reshape(n_blocks, block)
        c, out = jax.lax.scan(one, c, ks)
        starts, ys = out if keep else (None, out)
        ys = jax.tree_util.tree_map(lambda y: y.reshape(n_blocks * block, *y.shape[2:]), ys)
        if tail:
            tail_start = c
            c, ys_tail = forward(p, c, jnp.arange(n_blocks * block, steps), False)
            ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
            starts = (starts, tail_start) if keep else None
        return c, ys, starts

    @jax.custom_vjp
    def run(p, c):
        c, ys, _ = blocks(p, c, False)
        return c, ys

    def fwd(p, c):
        p_value = [x.value for x in p]
        c_value = [x.value for x in c]
        c_out, ys, stored = blocks(p_value, c_value, True)
        # Which parameters are differentiated, carried in the residual's structure: the
        # perturbed ones as (value, None), the others as (None, value).
        split = [(x.value, None) if x.perturbed else (None, x.value) for x in p]
        return (c_out, ys), (split, stored)

    def bwd(residual, cotangent):
        split, stored = residual
        ct_c, ct_ys = cotangent
        active = [free is not None for free, _ in split]
        p_free = [free for free, _ in split if free is not None]

        def params_of(free):
            it = iter(free)
            return [next(it) if on else fixed for on, (_, fixed) in zip(active, split)]

        ct_c = [_dense(ct) for ct, on in zip(ct_c, c_float) if on]
        ct_ys = jax.tree_util.tree_map(_dense, ct_ys, is_leaf=_is_symbolic_zero)

        def back(state, xs):
            """Step ``k`` backwards: its vjp at its stored carry."""
            ct_c, ct_p = state
            c_k, ct_y, k = xs

            def f(free, c_diff):
                it = iter(c_diff)
                c = [next(it) if on else x for on, x in zip(c_float, c_k)]
                c_next, y = step(params_of(free), c, k)
                return [x for x, on in zip(c_next, c_float) if on], y

            c_diff = [x for x, on in zip(c_k, c_float) if on]
            _, vjp = jax.vjp(f, p_free, c_diff)
            d_p, d_c = vjp((ct_c, ct_y))
            return (d_c, jax.tree_util.tree_map(jnp.add, ct_p, d_p)), None

        def backward(state, c_start, ks, ct_ys):
            """Recompute the carries of the steps ``ks`` from ``c_start``, then run them
            backwards."""
            (_, (carries, _)) = forward(params_of(p_free), c_start, ks, True)
            return jax.lax.scan(back, state, (carries, ct_ys, ks), reverse=True)[0]

        state = (ct_c, jax.tree_util.tree_map(jnp.zeros_like, p_free))
        if block is None:
            state = jax.lax.scan(back, state, (stored, ct_ys, jnp.arange(steps)), reverse=True)[0]
        else:
            starts = stored
            split_at = n_blocks * block
            if tail:
                starts, tail_start = stored
                ct_tail = jax.tree_util.tree_map(lambda y: y[split_at:], ct_ys)
                state = backward(state, tail_start, jnp.arange(split_at, steps), ct_tail)
            ct_blocks = jax.tree_util.tree_map(
                lambda y: y[:split_at].reshape(n_blocks, block, *y.shape[1:]), ct_ys
            )
            ks = jnp.arange(split_at).reshape(n_blocks, block)

            def back_block(state, xs):
                c_start, ks, ct = xs
                return backward(state, c_start, ks, ct), None

            state = jax.lax.scan(back_block, state, (starts, ks, ct_blocks), reverse=True)[0]
        ct_c0, ct_p = state
        it_p, it_c = iter(ct_p), iter(ct_c0)
        return (
            [next(it_p) if on else None for on in active],
            [next(it_c) if on else None for on in c_float],
        )

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    c_out, ys = run(p_leaves, c_leaves)
    return c_def.unflatten(c_out), ys
