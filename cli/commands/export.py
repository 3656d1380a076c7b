"""``diffwmr export``: a tuning run's gains as a ROS 2 parameters file
(:mod:`diffwmr_tuning.export`)."""

from __future__ import annotations

import os

from diffwmr_tuning.export import control_period, law_summary, parameters, read_gains, ros_params

from diffwmr.files import write_atomic

HELP = "write a tuning run's gains as a ROS 2 parameters file (YAML)"


def configure(parser):
    parser.add_argument(
        "--gains", required=True, metavar="result.json", help="a tuning result (or its run dir)"
    )
    parser.add_argument(
        "--ros-params", required=True, metavar="FILE.yaml", help="the ROS 2 parameters file"
    )
    parser.add_argument(
        "--node", help="the controller node's name (default: the result's controller)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing FILE.yaml")


def run(args):
    """Write ``--ros-params`` from the ``--gains`` result (``--force``: over an old one)."""
    gains, result = read_gains(args.gains)
    controller = str(result.get("controller", ""))
    node = args.node or controller
    period = control_period(result, args.gains)
    comment = (
        f"diffwmr export of {args.gains}: {controller or '?'} gains "
        f"({result.get('selected', 'tuned')}) for example {result.get('example', '?')}, "
        f"control period {period} s"
    )
    summary = law_summary(controller)
    if summary:
        comment += f"\nlaw: {summary}"
    text = ros_params(gains, node, comment, controller or None, period)
    # lexists: a dangling symbolic link is an existing name too
    if os.path.lexists(args.ros_params) and not args.force:
        raise ValueError(f"--ros-params {args.ros_params} exists; pass --force to overwrite it")
    write_atomic(args.ros_params, text)
    print(
        f"wrote {len(parameters(gains))} parameters of node {node} to {args.ros_params} "
        f"(control period {period} s)"
    )
