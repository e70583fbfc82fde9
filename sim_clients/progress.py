"""The progress bar of every long run (recording, training, benchmarks, in our world and LIBERO's)."""

from __future__ import annotations

import sys


def bar(total: int, desc: str, initial: int = 0):
    """A tqdm progress bar on stderr: redrawn in place on a terminal; written to a log file at
    most every 30 s (with plain characters), so that long background runs show where they are."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, initial=initial, file=sys.stderr, ascii=not tty,
                mininterval=0.2 if tty else 30.0, dynamic_ncols=tty)
