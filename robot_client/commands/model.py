"""``reguide-robot model``: write the arm's MJCF for reguide-proxy --profile joint --robot-model."""

from __future__ import annotations

import sys
from pathlib import Path


def add(sub) -> None:
    m = sub.add_parser("model", help="write the arm's MJCF for reguide-proxy --profile joint --robot-model")
    m.add_argument("-o", "--out", type=Path, required=True)


def run(args) -> int:
    from ..twin import arm_spec

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(arm_spec(fingers=False).to_xml())
    print(f"{args.out}: for reguide-proxy serve --profile joint --robot-model {args.out} --robot-site tcp",
          file=sys.stderr)
    return 0
