"""``diffwmr export``: a tuning run's gains as a ROS 2 parameters file
(:mod:`diffwmr_tuning.export`)."""

from __future__ import annotations

import os

from diffwmr_tuning.export import parameters, read_gains, ros_params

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
    node = args.node or str(result.get("controller", ""))
    comment = (
        f"diffwmr export of {args.gains}: {result.get('controller', '?')} gains "
        f"({result.get('selected', 'tuned')}) for example {result.get('example', '?')}"
    )
    text = ros_params(gains, node, comment)
    if os.path.exists(args.ros_params) and not args.force:
        raise ValueError(f"--ros-params {args.ros_params} exists; pass --force to overwrite it")
    write_atomic(args.ros_params, text)
    print(f"wrote {len(parameters(gains))} parameters of node {node} to {args.ros_params}")
