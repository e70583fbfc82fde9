"""``reguide-sim grounding``: the perception grounding of one episode's first scene, drawn."""

from __future__ import annotations

import json
from pathlib import Path


def add(sub) -> None:
    gr = sub.add_parser("grounding", help="the perception grounding of one episode's first scene, drawn")
    gr.add_argument("--cell", required=True, help="cell name, axis letter or 'all'")
    gr.add_argument("--trial", type=int, default=0)
    gr.add_argument("-o", "--out", type=Path, required=True, help="folder for registration.png and .json")
    gr.add_argument("--detector", default="geometric",
                    help="geometric, oracle-seg, grounding-dino:DIR or owlv2:DIR (default: geometric)")


def run(args) -> None:
    """One picture per cell (``--cell`` takes a name, an axis letter or ``all``); with more than
    one cell, ``summary.json`` in OUT holds the instructed referents' errors pooled."""
    import numpy as np

    from ..cells import select
    from ..perception import picture

    cells = select(args.cell)
    rows = []
    for cell in cells:
        folder = args.out / cell.name if len(cells) > 1 else args.out
        r = picture(cell.name, args.trial, folder, args.detector)
        rows.append(r)
        errors = ", ".join(f"{n} {100 * e:.1f} cm" for n, e in r["horizontal_error_m"].items())
        print(f"{r['cell']} trial {r['trial']}: {r['failure'] or 'registered'} in {r['registration_s']:.2f} s; "
              f"horizontal errors: {errors}")
    if len(cells) > 1:
        errors = [r["horizontal_error_m"][n] for r in rows for n in r["instructed"] if n in r["horizontal_error_m"]]
        summary = {"detector": args.detector, "trial": args.trial, "cells": len(rows),
                   "failures": [r["cell"] for r in rows if r["failure"]],
                   "instructed_error_m": {"median": float(np.median(errors)), "p90": float(np.percentile(errors, 90)),
                                          "max": float(np.max(errors))},
                   "registration_s": {"median": float(np.median([r["registration_s"] for r in rows])),
                                      "max": float(np.max([r["registration_s"] for r in rows]))}}
        (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        print(json.dumps(summary))
    print(f"wrote {args.out}")
