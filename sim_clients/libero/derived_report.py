"""The report of the LIBERO scripted check with the side channel derived at the proxy
(``docs/results/derived-grounding/libero-scripted/run.sh``): each episode sending the oracle side
channel (method ``reguide``) beside the same episode sending only openpi's keys to a proxy with
``--client libero-openpi`` (``reguide:zero``; LIBERO-10's living-room scenes through
``libero-openpi-living``, LIBERO-Object's floor scenes through ``libero-openpi-object``), in the
instructed and the habitual halves.

    python -m sim_clients.libero.derived_report OUT > OUT/report.md

It reads ``OUT/{instructed,habitual}{,-living,-floor}/episodes.jsonl`` (those there) and checks
the issue's targets: a transport on every habitual episode where the oracle gave one, none on an
instructed episode where the oracle gave none; and the registration error of the instructed
referents (the derived side channel's first registration, from the replies, against the boxes the
client read at the first observation).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

HALVES = tuple((half, (half, f"{half}-living", f"{half}-floor")) for half in ("instructed", "habitual"))
ORACLE, DERIVED = "reguide", "reguide:zero"


def _episodes(folder: Path) -> list[dict]:
    path = folder / "episodes.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


DESCRIBED = re.compile(r"(.+?)@(-?[\d.]+),(-?[\d.]+)->(.+?)@(-?[\d.]+),(-?[\d.]+)$")
"""One clause of a derived side channel's description (`proxy.derive.stage.Derivation.describe`):
``OBJECT@x,y->DESTINATION@x,y``."""


def described(text: str | None) -> list[tuple[str, np.ndarray, str, np.ndarray]] | None:
    """Per clause of a `Derivation.describe` string (object, its x y, destination, its x y), or
    None for an empty or malformed one."""
    out = []
    for part in (text or "").split("; "):
        m = DESCRIBED.match(part)
        if not m:
            return None
        out.append((m[1], np.array([float(m[2]), float(m[3])]), m[4], np.array([float(m[5]), float(m[6])])))
    return out


def _errors(record: dict) -> list[float] | None:
    """[m] Per clause the horizontal error of the derived object and destination."""
    clauses = described(record.get("derived")) if record.get("referents") else None
    if clauses is None:
        return None
    out = []
    for (_, o, _, d), (obj, dest) in zip(clauses, record["referents"]):
        out += [float(np.linalg.norm(o - obj[1:])), float(np.linalg.norm(d - dest[1:]))]
    return out


def cm(values: list[float]) -> str:
    """``median / p90`` of errors [m] in cm, or ``-`` for none."""
    if not values:
        return "-"
    return f"{100 * np.median(values):.1f} / {100 * np.quantile(values, 0.9):.1f}"


def report(out: Path) -> str:
    head = ["# The LIBERO scripted check with the side channel derived at the proxy", "",
             f"`{out}`: the oracle side channel (`reguide`) beside openpi's keys alone through a proxy with "
             "`--client libero-openpi` (`libero-openpi-living` for LIBERO-10's living-room scenes, B1, B2, D2 "
             "and O5, where the run has a `-living` half; `libero-openpi-object` for LIBERO-Object's floor scenes, "
             "C1 and C3), "
             "`reguide:zero`, on the same stored states. Transports by trial; successes of 2; the registration "
             "error (median / p90 over the episodes' instructed objects and destinations, cm) of the derived "
             "side channel's first registration; where a derived episode was never guided, why.", ""]
    lines, verdicts = [], []
    all_errors = []
    for half, folders in HALVES:
        rows = [r for f in folders for r in _episodes(out / f)]
        if not rows:
            continue
        by = {(r["method"], r["cell"], r["trial"]): r for r in rows}
        cells = list(dict.fromkeys(r["cell"] for r in rows))
        lines += [f"## {half.capitalize()}", "",
                  "| cell | oracle transports | derived transports | oracle successes | derived successes | "
                  "registration error, cm | derived: not guided because |", "|---|---|---|---|---|---|---|"]
        missed, false, pairs = [], [], 0
        for cell in cells:
            trials = sorted({t for (_, c, t) in by if c == cell})
            o = [by.get((ORACLE, cell, t)) for t in trials]
            d = [by.get((DERIVED, cell, t)) for t in trials]
            errors = [e for r in d if r for e in (_errors(r) or [])]
            all_errors += errors
            causes = sorted({r["derived_cause"] for r in d if r and not r.get("derived") and r.get("derived_cause")})
            lines.append(f"| {cell} | {', '.join(str(r['transports']) if r else '-' for r in o)} | "
                         f"{', '.join(str(r['transports']) if r else '-' for r in d)} | "
                         f"{sum(bool(r and r['success']) for r in o)} | {sum(bool(r and r['success']) for r in d)} | "
                         f"{cm(errors)} | {'; '.join(causes) or ''} |")
            for t, a, b in zip(trials, o, d):
                if a is None or b is None:
                    continue
                pairs += 1
                if half == "habitual" and a["transports"] and not b["transports"]:
                    missed.append(f"{cell}/{t}")
                if half == "instructed" and not a["transports"] and b["transports"]:
                    false.append(f"{cell}/{t}")
        lines.append("")
        if half == "habitual":
            verdicts.append(f"- Habitual: a transport on every episode where the oracle gave one: "
                            f"**{'met' if not missed else 'not met'}** ({pairs} pairs; missed: "
                            f"{', '.join(missed) or 'none'}).")
        else:
            verdicts.append(f"- Instructed: no transport where the oracle gave none: "
                            f"**{'met' if not false else 'not met'}** ({pairs} pairs; false transports: "
                            f"{', '.join(false) or 'none'}).")
    verdicts.append(f"- Registration of the instructed referents, median / p90: {cm(all_errors)} cm "
                    f"({len(all_errors)} referents).")
    return "\n".join(head + ["## Targets", "", *verdicts, ""] + lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(report(Path(sys.argv[1])))
