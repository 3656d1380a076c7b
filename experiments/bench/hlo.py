"""Fusion counts of the rollout's loops (issue 28): how many kernels XLA:CPU compiles each
step of the forward pass and of both reverse-mode adjoints into, for the Example 3.9 law.

XLA:CPU has no multi-output fusion: every fusion of a loop body is a kernel of its own that
re-evaluates whatever it needs of the step, so the number of batch-wide fusions a step
compiles to, and their size, is the step's cost. Counted in the optimised HLO
(``jax.jit(f).lower(...).compile().as_text()``): the ``fusion`` instructions of each
``while`` body; *batch-wide*: those whose output has the batch as a dimension; *[B, 2|3]*:
those writing a ``[B, 2]`` or ``[B, 3]`` array (the transposes of indexing a (2,)/(3,)
vector); *ops*: the instructions inside the batch-wide fusions (a nested computation counted
where it is called). Run:

    python -m experiments.bench.hlo [--batch 128] [--dtype float32]

It ends with the vector registers the forward pass's machine code uses at the preferred
vector widths 256 (XLA:CPU's default) and 512 (diffwmr's, ``diffwmr._xla.VECTOR_FLAG``).
"""

from __future__ import annotations

import argparse
import re

import jax
import jax.numpy as jnp

from experiments.bench import rollout

_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$")
_FUSION = re.compile(r"= (\S+) fusion\(.*?calls=%([\w.\-]+)")
_CALLS = re.compile(r"(?:calls|to_apply)=%([\w.\-]+)")


def computations(hlo):
    """``{name: [instruction lines]}`` of an HLO module's text."""
    comps, name = {}, None
    for line in hlo.splitlines():
        header = _HEADER.match(line)
        if header and not line.startswith(" "):
            name = header.group(1)
            comps[name] = []
        elif name is not None and line.strip() != "}":
            comps[name].append(line)
    return comps


def size(comps, name):
    """Instructions of computation ``name``, nested calls included."""
    lines = comps.get(name, [])
    return len(lines) + sum(size(comps, c) for line in lines for c in _CALLS.findall(line))


def loops(hlo, batch):
    """``(fusions, batch-wide, [B, 2|3], ops)`` of each ``while`` body, in program order."""
    comps = computations(hlo)
    wide = re.compile(rf"\[(?:\d+,)?{batch}(?:,\d+)?\]")
    pad = re.compile(rf"\[(?:{batch},[23]|[23],{batch})\]")
    out = []
    for body in re.findall(r"body=%([\w.\-]+)", hlo):
        fusions = [m.groups() for line in comps[body] if (m := _FUSION.search(line))]
        batched = [(shape, size(comps, c)) for shape, c in fusions if wide.search(shape)]
        pads = sum(1 for shape, _ in batched if pad.search(shape))
        out.append((len(fusions), len(batched), pads, sum(n for _, n in batched)))
    return out, len(re.findall(r"= \S+ fusion\(", hlo))


def programs(batch, dtype):
    """The forward pass and value_and_grad of the accumulated ISE (both adjoints)."""
    _, gains = rollout.law()
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains)
    q0 = jnp.asarray(rollout.starts(batch), dtype)
    cost = rollout.tracking_cost
    yield "forward", cost(), (gains, q0)
    for adjoint in ("autodiff", "recompute"):
        yield f"value_and_grad, {adjoint}", jax.value_and_grad(cost(adjoint=adjoint)), (gains, q0)


def table(batch, dtype):
    lines = [
        f"Fusions of the loops ({batch} starts, {dtype}, accumulated position ISE, "
        f"{rollout.STEPS} steps): per while body, fusions / batch-wide / [B, 2|3] / ops in "
        "the batch-wide ones; the whole program's fusions.",
        "",
        "| program | loops | whole program |",
        "|---|---|---:|",
    ]
    for name, fn, args in programs(batch, dtype):
        bodies, total = loops(jax.jit(fn).lower(*args).compile().as_text(), batch)
        text = "; ".join(f"{f} / {b} / {p} / {n}" for f, b, p, n in bodies)
        lines.append(f"| {name} | {text} | {total} |")
    return lines


def vector_registers(batch, dtype, width):
    """``{"xmm": …, "ymm": …, "zmm": …}``: the vector registers the machine code of the
    forward pass names (``objdump -d`` of XLA's object files, ``xla_dump_to``) when compiled
    with ``xla_cpu_prefer_vector_width=width``: which vectors XLA:CPU emits on this host."""
    import glob
    import subprocess
    import tempfile

    _, gains = rollout.law()
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains)
    q0 = jnp.asarray(rollout.starts(batch), dtype)
    with tempfile.TemporaryDirectory() as directory:
        options = {"xla_cpu_prefer_vector_width": width, "xla_dump_to": directory}
        jax.jit(rollout.tracking_cost()).lower(gains, q0).compile(compiler_options=options)
        code = "".join(
            subprocess.run(["objdump", "-d", f], capture_output=True, text=True).stdout
            for f in glob.glob(f"{directory}/*.o")
        )
    return {r: len(re.findall(rf"%{r}\d", code)) for r in ("xmm", "ymm", "zmm")}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = parser.parse_args(argv)
    with jax.enable_x64(args.dtype == "float64"):
        print("\n".join(table(args.batch, args.dtype)))
        from experiments.bench import isa

        print(f"\nVector registers in the forward pass's machine code ({isa()} host):")
        for width in (256, 512):
            registers = vector_registers(1024, args.dtype, width)
            print(f"- xla_cpu_prefer_vector_width={width}: {registers}")


if __name__ == "__main__":
    main()
