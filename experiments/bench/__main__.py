"""Run every benchmark and collect their tables: ``python -m experiments.bench`` (≈ 5 min).

Each benchmark runs in its own process (rollouts and Monte Carlo in float32, tuning once in
float64 and once, its swarms only, in float32) and writes its table next to itself; this
runner concatenates them into ``experiments/bench/RESULTS.md`` — the tables the README quotes
(``--only`` reruns some; the others enter as they were last written).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
# name → (module of experiments.bench, its arguments, the table it writes)
BENCHMARKS = {
    "rollout": ("rollout", (), "rollout.md"),
    "montecarlo": ("montecarlo", (), "montecarlo.md"),
    "tuning": ("tuning", (), "tuning.md"),
    "tuning_float32": ("tuning", ("--dtype", "float32"), "tuning_float32.md"),
    # the forward pass against a C kernel (a line saying so where there is no C compiler)
    "anchor_c": ("anchor_c", (), "anchor_c.md"),
    "anchor_c_float64": ("anchor_c", ("--dtype", "float64"), "anchor_c_float64.md"),
    # the study under the standard conditions (noise) against its noise-free runs and C
    "noise": ("noise", (), "noise.md"),
    # simulate's tiled batch against vmap(simulate), on 1 and 2 devices
    "tiles": ("tiles", ("--repeats", "15"), "tiles.md"),
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=BENCHMARKS, nargs="*", default=list(BENCHMARKS))
    args = parser.parse_args(argv)
    for name in args.only:
        print(f"== {name}", flush=True)
        module, module_args, _ = BENCHMARKS[name]
        subprocess.run(
            [sys.executable, "-m", f"experiments.bench.{module}", *module_args], check=True
        )
    # every table, the ones not rerun (--only) as they were last written
    sections = [
        f"## {name}\n\n" + (HERE / table).read_text().strip()
        for name, (_, _, table) in BENCHMARKS.items()
        if (HERE / table).exists()
    ]
    text = "# Benchmarks\n\n" + "\n\n".join(sections) + "\n"
    (HERE / "RESULTS.md").write_text(text)
    print(f"wrote {HERE / 'RESULTS.md'}")


if __name__ == "__main__":
    main()
