"""``diffwmr example N``: run one of the book's worked examples and write its NPZ and PNG."""

from __future__ import annotations

from pathlib import Path

from ..common import check_out

HELP = "reproduce one of the book's worked examples: NPZ + PNG"


def configure(p):
    p.add_argument("num", help="the book's example number, e.g. 3.9")
    p.add_argument("--out", default="out", help="output directory (default: out)")


def run(args):
    """Run example ``N`` and write its NPZ and PNG into ``--out`` (locked)."""
    from diffwmr import book
    from diffwmr.files import lock

    profile = args.num in book.PROFILE_EXAMPLES  # a planning example (3.17): a velocity profile
    setup = book.profile_example(args.num) if profile else book.example(args.num)
    out = Path(args.out)
    check_out(out, ())  # (a file, or not writable: refused before anything runs)
    with lock(out):
        _write_example(args.num, setup, profile, out)


def _write_example(num, setup, profile, out):
    """Run example ``num`` (its ``setup``) and write its NPZ and PNG into ``out``."""
    import numpy as np

    from diffwmr.files import write_npz
    from diffwmr.plot import plot_rollout

    stem = f"example_{num}"
    if profile:
        from diffwmr.velocity_profile import save_profile

        rollout = setup.run()
        npz, png = save_profile(rollout, out, stem, title=f"Example {num}: {setup.title}")
        print(
            f"Example {num} ({setup.title}): {len(rollout.u)} points, "
            f"total time {float(rollout.total_time):.4f} s"
        )
        print(f"wrote {npz} and {png}")
        return
    rollout = setup.run()
    write_npz(
        out / f"{stem}.npz",
        t=np.asarray(rollout.t),
        q=np.asarray(rollout.q),
        u=np.asarray(rollout.u),
    )
    names = (
        ("v [m/s]", "α [rad]") if setup.model.command == "ackermann" else ("v [m/s]", "ω [rad/s]")
    )
    plot_rollout(
        rollout,
        setup.reference,
        title=f"Example {num}: {setup.title}",
        command_names=names,
        path=out / f"{stem}.png",
    )
    q_end = np.asarray(rollout.q[-1])
    print(
        f"Example {num} ({setup.title}): {setup.steps} steps of {setup.dt} s, "
        f"final pose ({q_end[0]:.4f}, {q_end[1]:.4f}, {q_end[2]:.4f})"
    )
    print(f"wrote {out / (stem + '.npz')} and {out / (stem + '.png')}")
