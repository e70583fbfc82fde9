"""``reguide-sim compare``: two bench runs compared episode by episode (same method, cell, trial)."""

from __future__ import annotations

from pathlib import Path


def add(sub) -> None:
    k = sub.add_parser("compare", help="two bench runs compared episode by episode (same method, cell, trial)")
    k.add_argument("a", type=Path, help="a folder `bench --out` wrote")
    k.add_argument("b", type=Path)
    k.add_argument("-o", "--out", type=Path, default=None, help="also write the comparison (markdown) here")


def run(args) -> None:
    from ..benchmark.compare import compare, markdown

    text = markdown(compare(args.a, args.b))
    print(text, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
