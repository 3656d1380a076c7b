"""Figures for rollouts (matplotlib is imported lazily, with the non-interactive Agg backend)."""

from __future__ import annotations

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def reference_path(reference, t):
    """(n, 2) reference positions at the times ``t`` (n,), as NumPy (one compiled program:
    sampling op by op took seconds)."""
    from diffwmr.references import sampled

    ref = sampled(reference, np.asarray(t))
    return np.stack([np.asarray(ref.x), np.asarray(ref.y)], axis=-1)


def plot_rollout(rollout, reference=None, title=None, command_names=("v", "ω"), path=None):
    """Book-style figure: the path (start, end, reference) and the commands over time.

    Args:
        rollout: a :class:`~diffwmr.Rollout` (unbatched).
        reference: the reference followed, drawn as a dashed path or a goal marker.
        title: figure title.
        command_names: labels of ``u[:, 0]`` and ``u[:, 1]``.
        path: if given, the PNG is written there.
    Returns:
        The matplotlib figure.
    """
    plt = _pyplot()
    t, q, u = (np.asarray(a) for a in rollout)
    fig, (ax_path, ax_u0, ax_u1) = plt.subplots(
        1, 3, figsize=(13, 4), gridspec_kw={"width_ratios": [1.4, 1, 1]}
    )
    if reference is not None:
        ref_xy = reference_path(reference, t)
        if np.ptp(ref_xy, axis=0).max() > 1e-9:
            ax_path.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1, label="reference")
        else:
            ax_path.plot(*ref_xy[-1], "kx", ms=10, mew=2, label="goal")
    ax_path.plot(q[:, 0], q[:, 1], "C0", lw=1.5, label="robot")
    ax_path.plot(q[0, 0], q[0, 1], "o", color="C2", label="start")
    ax_path.plot(q[-1, 0], q[-1, 1], "s", color="C3", label="end")
    scale = 0.05 * max(np.ptp(q[:, :2], axis=0).max(), 0.1)
    for k in np.linspace(0, len(q) - 1, 8).astype(int):
        ax_path.arrow(
            q[k, 0],
            q[k, 1],
            scale * np.cos(q[k, 2]),
            scale * np.sin(q[k, 2]),
            head_width=0.4 * scale,
            color="C0",
            alpha=0.6,
        )
    ax_path.set(xlabel="x [m]", ylabel="y [m]", aspect="equal")
    ax_path.legend(fontsize=8)
    ax_path.grid(alpha=0.3)
    for ax, k, name in ((ax_u0, 0, command_names[0]), (ax_u1, 1, command_names[1])):
        ax.step(t[:-1], u[:, k], where="post", lw=1.2)
        ax.set(xlabel="t [s]", ylabel=name)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        from diffwmr.files import save_figure

        save_figure(fig, path)  # atomically, never through a link
    return fig
