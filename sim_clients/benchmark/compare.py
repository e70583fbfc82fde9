"""Two runs of the benchmark compared episode by episode (`reguide-sim compare A B`).

Episodes pair by method, cell and trial, that is by initial state. The comparison is the check
that a change of the code changes no outcome (a refactoring: every episode the same, to the
step), and the measure of one that does (the paired wins and losses, with McNemar's exact test).
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

from ..errors import SimInputError
from .stats_tests import mcnemar

SAME = ("success", "steps", "transports", "causes")
"""What must agree for two paired episodes to be the same."""


def _episodes(folder: Path) -> dict[tuple[str, str, int], dict]:
    """A run's episodes by (method, cell, trial), from its ``results.json`` (or the
    ``results.json.gz`` that docs/results keeps of a large one)."""
    path = Path(folder) / "results.json"
    packed = path.with_name("results.json.gz")
    if not path.is_file() and not packed.is_file():
        raise FileNotFoundError(f"{path}: no such file (a folder `reguide-sim bench --out` wrote)")
    try:
        text = path.read_text() if path.is_file() else gzip.decompress(packed.read_bytes()).decode()
        methods = json.loads(text)["methods"]
        return {(m, cell, e["trial"]): e for m, cells in methods.items() for cell, c in cells.items()
                for e in c["episodes"]}
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SimInputError(f"{path}: not the results of a benchmark run ({exc})") from None


def compare(a: Path, b: Path) -> dict:
    """Per method: paired episodes, successes in each run, how many agree on each of `SAME`,
    wins of `b` over `a` and losses, McNemar's p; and the paired episodes that differ."""
    ea, eb = _episodes(a), _episodes(b)
    keys = sorted(set(ea) & set(eb))
    if not keys:
        raise SimInputError(f"{a} and {b} share no episode (method, cell, trial)")
    out: dict = {"a": str(a), "b": str(b), "methods": {}, "differences": []}
    for m in sorted({k[0] for k in keys}):
        mine = [k for k in keys if k[0] == m]
        wins = sum(eb[k]["success"] and not ea[k]["success"] for k in mine)
        losses = sum(ea[k]["success"] and not eb[k]["success"] for k in mine)
        out["methods"][m] = {"paired": len(mine), "successes_a": sum(ea[k]["success"] for k in mine),
                             "successes_b": sum(eb[k]["success"] for k in mine),
                             **{f"same_{f}": sum(ea[k].get(f) == eb[k].get(f) for k in mine) for f in SAME},
                             "wins": wins, "losses": losses, "p": mcnemar(wins, losses)}
    for k in keys:
        if any(ea[k].get(f) != eb[k].get(f) for f in SAME):
            out["differences"].append({"method": k[0], "cell": k[1], "trial": k[2],
                                       **{f: [ea[k].get(f), eb[k].get(f)] for f in SAME}})
    return out


def markdown(result: dict, limit: int = 20) -> str:
    lines = [f"# Paired comparison of two benchmark runs\n\nA: `{result['a']}`; B: `{result['b']}`. Episodes pair "
             "by method, cell and trial (the same initial state).\n",
             "| method | paired | successes A | successes B | same success | same steps | same transports | "
             "same causes | B wins | B losses | McNemar p |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in result["methods"].items():
        lines.append(f"| {m} | {r['paired']} | {r['successes_a']} | {r['successes_b']} | {r['same_success']} | "
                     f"{r['same_steps']} | {r['same_transports']} | {r['same_causes']} | {r['wins']} | "
                     f"{r['losses']} | {r['p']:.3g} |")
    diff = result["differences"]
    lines.append(f"\n{len(diff)} paired episodes differ" + (":" if diff else "."))
    for d in diff[:limit]:
        lines.append(f"- {d['method']} {d['cell']} trial {d['trial']}: "
                     + "; ".join(f"{f} {d[f][0]} -> {d[f][1]}" for f in SAME if d[f][0] != d[f][1]))
    if len(diff) > limit:
        lines.append(f"- ... and {len(diff) - limit} more")
    return "\n".join(lines) + "\n"
