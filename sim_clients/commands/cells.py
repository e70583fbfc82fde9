"""``reguide-sim cells``: list the composition cells."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add(sub) -> None:
    c = sub.add_parser("cells", help="list the composition cells")
    c.add_argument("--json", action="store_true")
    c.add_argument(
        "--write-states",
        action="store_true",
        help="regenerate the stored initial states (with --file: validate the file's cells, store beside it)",
    )
    c.add_argument(
        "--file", type=Path, default=None, help="cells defined in a JSON file (see sim_clients/cell_files.py)"
    )


def run(args) -> None:
    from ..cells import CELLS, write_states

    if args.file is not None:
        from .. import cell_files
        cells = cell_files.load(args.file)
        if args.write_states:
            print(
                f"stored the validated initial states in {cell_files.write_states(args.file, progress=True)}",
                file=sys.stderr,
            )
    else:
        cells = CELLS
        if args.write_states:
            write_states()
    rows = [c.describe() for c in cells.values()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'cell':<5}{'axis':<15}{'anchor':<28}{'change':<48}instruction")
    for r in rows:
        print(f"{r['cell']:<5}{r['axis']:<15}{r['anchor']:<28}{r['change']:<48}{r['instruction']}")
