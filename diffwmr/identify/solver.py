"""Levenberg–Marquardt for the multiple-shooting fit of :mod:`~diffwmr.identify.fitting`:
parameters ``theta`` (p,) shared by every window and a start pose (3,) of each window, whose
residuals depend on the shared parameters and their own pose only.

Each window's Jacobian is a ``jacfwd`` of ``p + 3`` directions, vmapped over the windows; the
normal equations ``JᵀJ δ = Jᵀr`` are kept as their blocks — ``H_ss`` (p, p), ``H_sp``
(W, p, 3), ``H_pp`` (W, 3, 3) — and solved by eliminating the block-diagonal poses (the
Schur complement ``H_ss − Σ H_sp H_pp⁻¹ H_ps``), so the cost grows with the samples and not
with the number of windows squared. The same elimination gives the shared parameters'
*profiled* Jacobian ``J_s − J_p H_pp⁻¹ H_ps`` (:func:`profiled`), whose ``JᵀJ`` is the
shared block of the full inverse (Frisch–Waugh–Lovell): the σ of :mod:`.residuals` apply
to it unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

HUBER = 3.0
"""The Huber loss's threshold (in noise σ): a residual beyond it counts linearly, so an
isolated outlier does not move the parameters (95 % efficiency costs nothing at 3 σ)."""


def huber(z, threshold=HUBER):
    """Residuals whose squares are the Huber loss ``2ρ(z)``: ``z`` within ``±threshold``,
    ``sign(z) √(2 c |z| − c²)`` beyond (continuous, with a continuous derivative)."""
    a = jnp.abs(z)
    outside = a > threshold
    safe = jnp.where(outside, a, threshold)
    return jnp.where(outside, jnp.sign(z) * jnp.sqrt(2 * threshold * safe - threshold**2), z)


def jacobians(residual, theta, pose, series, pose_free):
    """Per-window ``(J_s (W, k, p), J_p (W, k, 3), r (W, k))`` of
    ``residual(theta, pose_w, series_w)``; ``J_p`` is zero when the poses are fixed."""

    def one(pose_w, series_w):
        if pose_free:
            f = lambda th, pw: (residual(th, pw, series_w),) * 2
            (js, jp), r = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(theta, pose_w)
        else:
            js, r = jax.jacfwd(lambda th: (residual(th, pose_w, series_w),) * 2, has_aux=True)(
                theta
            )
            jp = jnp.zeros((r.shape[0], 3), r.dtype)
        return js, jp, r

    return jax.vmap(one)(pose, series)


def _blocks(js, jp, r, pose_free):
    hss = jnp.einsum("wkp,wkq->pq", js, js)
    hsp = jnp.einsum("wkp,wkq->wpq", js, jp)
    hpp = jnp.einsum("wkp,wkq->wpq", jp, jp)
    if not pose_free:
        hpp = hpp + jnp.eye(3)
    return hss, hsp, hpp, jnp.einsum("wkp,wk->p", js, r), jnp.einsum("wkp,wk->wp", jp, r)


def _step(blocks, lam, held):
    """The damped Gauss–Newton step ``(δ_s, δ_p)`` (Marquardt's diagonal scaling), the
    shared parameters ``held`` (p,) bool kept where they are."""
    hss, hsp, hpp, gs, gp = blocks
    keep = ~held
    hss = jnp.where(keep[:, None] & keep[None, :], hss, jnp.diag(held.astype(hss.dtype)))
    hsp, gs = hsp * keep[None, :, None], gs * keep
    hss = hss + lam * jnp.diag(jnp.diag(hss) + 1e-30)
    hpp = hpp + lam * (jnp.diagonal(hpp, axis1=1, axis2=2) + 1e-30)[..., None] * jnp.eye(3)
    a_sp = jnp.linalg.solve(hpp, jnp.swapaxes(hsp, 1, 2))  # H_pp⁻¹ H_ps (W, 3, p)
    a_g = jnp.linalg.solve(hpp, gp[..., None])[..., 0]
    schur = hss - jnp.einsum("wpk,wkq->pq", hsp, a_sp)
    delta_s = jnp.linalg.solve(schur, gs - jnp.einsum("wpk,wk->p", hsp, a_g))
    return delta_s, a_g - jnp.einsum("wkp,p->wk", a_sp, delta_s)


def levenberg_marquardt(residual, theta, pose, series, iterations, pose_free=True, held=None):
    """``iterations`` Levenberg–Marquardt steps from ``(theta, pose)``; returns the best
    ``(theta, pose, cost)``. Each iteration evaluates the residuals and their Jacobians
    once, at the trial point; a trial whose cost is not lower (or not finite) is refused
    (λ × 4) and the next step taken from the best point (λ / 3 on success). ``held`` (p,)
    bool: shared parameters kept at their start over the first half of the iterations (the
    fit's first pass holds the delay at each start's whole sample while the lag settles, as
    a search over delays would: a long replay otherwise trades the one for the other)."""
    held = jnp.zeros(theta.shape[0], bool) if held is None else jnp.asarray(held)

    def step(state, k):
        trial, trial_pose, best, best_pose, lam, best_cost, best_blocks = state
        js, jp, r = jacobians(residual, trial, trial_pose, series, pose_free)
        cost = 0.5 * jnp.sum(r * r)
        finite = jnp.all(jnp.isfinite(js)) & jnp.all(jnp.isfinite(jp))
        ok = jnp.isfinite(cost) & finite & (cost < best_cost)
        pick = lambda new, old: jnp.where(ok, new, old)
        best, best_pose, best_cost = pick(trial, best), pick(trial_pose, best_pose), pick(
            cost, best_cost
        )
        best_blocks = jax.tree_util.tree_map(pick, _blocks(js, jp, r, pose_free), best_blocks)
        lam = jnp.where(ok, lam / 3, lam * 4)
        delta_s, delta_p = _step(best_blocks, lam, held & (k < iterations // 2))
        trial_pose = best_pose - delta_p if pose_free else best_pose
        return (best - delta_s, trial_pose, best, best_pose, lam, best_cost, best_blocks), None

    p, w = theta.shape[0], pose.shape[0]
    zeros = lambda *shape: jnp.zeros(shape, theta.dtype)
    blocks = (zeros(p, p), zeros(w, p, 3), zeros(w, 3, 3) + jnp.eye(3), zeros(p), zeros(w, 3))
    inf = jnp.asarray(jnp.inf, theta.dtype)
    init = (theta, pose, theta, pose, jnp.asarray(1e-3, theta.dtype), inf, blocks)
    (_, _, best, best_pose, _, cost, _), _ = jax.lax.scan(step, init, jnp.arange(iterations))
    return best, best_pose, cost


def profiled(js, jp, pose_free):
    """The shared parameters' Jacobian with each window's pose directions projected out,
    ``J_s − J_p H_pp⁻¹ H_ps`` (W·k, p), and per window ``B = H_pp⁻¹ H_ps`` (W, 3, p) and
    ``H_pp⁻¹`` (W, 3, 3): the poses' covariance is ``s² (H_pp⁻¹ + B C Bᵀ)`` for the shared
    covariance ``s² C``."""
    js, jp = np.asarray(js), np.asarray(jp)
    if not pose_free:
        w, _, p = js.shape
        return js.reshape(-1, p), np.zeros((w, 3, p)), np.zeros((w, 3, 3))
    hpp = np.einsum("wkp,wkq->wpq", jp, jp)
    inv = np.linalg.inv(hpp)
    b = inv @ np.einsum("wkp,wkq->wpq", jp, js)
    return (js - jp @ b).reshape(-1, js.shape[2]), b, inv
