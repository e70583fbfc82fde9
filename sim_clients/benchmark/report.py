"""The benchmark's report: the paper's tables in Markdown and its figures as PNG."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..axes import AXES  # noqa: E402
from ..loop import EpisodeRecord, trigger  # noqa: E402
from .stats_tests import mcnemar, paired_bootstrap, wilson, wilson_bounds  # noqa: E402

COMPOSITIONAL = AXES[1:]
"""The simulated benchmark's axes; a results file may name its own (``axes``, the first the
training tasks'), as the robot protocol does."""


def collect(records: list[EpisodeRecord], methods: list[str], cells: list[tuple[str, str]]) -> dict:
    """The results' ``methods`` table from episode records: per method, per cell (name, axis),
    its successes, trials and episodes in trial order."""
    table = {}
    for m in methods:
        table[m] = {}
        for name, axis in cells:
            eps = sorted((r for r in records if r["method"] == m and r["cell"] == name), key=lambda r: r["trial"])
            table[m][name] = {"axis": axis, "successes": sum(r["success"] for r in eps), "trials": len(eps),
                              "episodes": eps}
    return table


def _episodes(cells: dict, axis: str | None = None) -> list[dict]:
    return [e for c in cells.values() if axis is None or c["axis"] == axis for e in c["episodes"]]


def _triggers(eps: list[dict]) -> Counter:
    """Replans under transport by the mechanism id of their cause."""
    by = Counter()
    for e in eps:
        for cause, k in e["causes"].items():
            by[trigger(cause)] += k
    return by


def _rate(eps: list[dict]) -> str:
    p, h = wilson(sum(e["success"] for e in eps), len(eps))
    return f"{100 * p:.1f}<sub>±{100 * h:.1f}</sub>" if eps else "-"


def write(results: dict, out: Path) -> Path:
    out = Path(out)
    methods = results["methods"]
    axes = tuple(results.get("axes") or AXES)
    compositional, orig = axes[1:], axes[0]
    resumed = results.get("resumed", 0)
    lines = [
        "# Paired compositional benchmark\n",
        f"Configuration: `{results['config']}`; wall time "
        f"{results['wall_s']} s"
        + (f" (after resuming {resumed} episodes of an interrupted run)" if resumed else "")
        + ".\n",
        "## Success per axis (%, 95% Wilson half-width)\n",
        "| method | " + " | ".join(axes) + " | All | Comp. Avg. |",
        "|---" * (len(axes) + 3) + "|",
    ]
    for m, cells in methods.items():
        comp = [
            wilson(sum(e["success"] for e in _episodes(cells, a)), len(_episodes(cells, a)))[0]
            for a in compositional
            if _episodes(cells, a)
        ]
        lines.append(
            f"| {m} | "
            + " | ".join(_rate(_episodes(cells, a)) for a in axes)
            + f" | {_rate(_episodes(cells))} | "
            + (f"{100 * np.mean(comp):.1f}" if comp else "-")
            + " |"
        )
    names = list(next(iter(methods.values())))
    lines += [
        "\n## Successes per cell\n",
        "| cell | axis | " + " | ".join(methods) + " |",
        "|---" * (len(methods) + 2) + "|",
    ]
    for c in names:
        first = next(iter(methods.values()))[c]
        lines.append(
            f"| {c} | {first['axis']} | "
            + " | ".join(f"{methods[m][c]['successes']}/{methods[m][c]['trials']}" for m in methods)
            + " |"
        )
    if "bare" in methods:
        lines += [
            "\n## Paired comparison with the bare backbone (exact two-sided McNemar)\n",
            "| method | axis | wins | losses | p |",
            "|---|---|---|---|---|",
        ]
        for m in (m for m in methods if m != "bare"):
            for a in (*compositional, orig, None):
                pairs = [
                    (b["success"], g["success"])
                    for c in names
                    if a is None or methods[m][c]["axis"] == a
                    for b, g in zip(methods["bare"][c]["episodes"], methods[m][c]["episodes"])
                ]
                w = sum(1 for b, g in pairs if g and not b)
                lo = sum(1 for b, g in pairs if b and not g)
                lines.append(f"| {m} | {a or 'all'} | {w} | {lo} | {mcnemar(w, lo):.3g} |")
    stages = ("grasp", "carry", "after arrival")
    lines += [
        "\n## Failure stages (failed episodes: where they stopped)\n",
        "| method | axis | failed | " + " | ".join(stages) + " |",
        "|---" * (len(stages) + 3) + "|",
    ]
    for m, cells in methods.items():
        for a in (*axes, None):
            stage = [e["failure_stage"] for e in _episodes(cells, a) if not e["success"]]
            if a is not None and not _episodes(cells, a):
                continue
            n = max(len(stage), 1)
            lines.append(
                f"| {m} | {a or 'all'} | {len(stage)} | "
                + " | ".join(f"{100 * stage.count(s) / n:.0f}%" for s in stages)
                + " |"
            )
    guided = [m for m in methods if m != "bare"]
    if guided:
        lines += [
            "\n## Interventions (guided methods)\n",
            "Episodes with a transport, transports per episode, and the replans spent under transport by "
            "the mechanism that started it (share).\n",
            "| method | axis | with transport | per episode | replans under transport by trigger |",
            "|---|---|---|---|---|",
        ]
        for m in guided:
            for a in (*axes, None):
                eps = _episodes(methods[m], a)
                if not eps:
                    continue
                by = _triggers(eps)
                total = max(sum(by.values()), 1)
                mix = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in by.most_common()) or "-"
                lines.append(
                    f"| {m} | {a or 'all'} | {100 * np.mean([e['transports'] > 0 for e in eps]):.0f}% | "
                    f"{np.mean([e['transports'] for e in eps]):.2f} | {mix} |"
                )
        lines += [
            "\n## Interventions per cell (guided methods)\n",
            "Transports started in each trial, in trial order, and the replans under transport by trigger.\n",
            "| cell | method | transports by trial | replans under transport by trigger | successes |",
            "|---|---|---|---|---|",
        ]
        for c in names:
            for m in guided:
                eps = methods[m][c]["episodes"]
                mix = ", ".join(f"{k} {v}" for k, v in _triggers(eps).most_common()) or "-"
                lines.append(f"| {c} | {m} | {', '.join(str(e['transports']) for e in eps)} | {mix} | "
                             f"{methods[m][c]['successes']}/{methods[m][c]['trials']} |")
    lines += _hand_back_table(methods, compositional)
    lines += _close_table(methods, compositional)
    lines += _grounding_table(methods, names, out, compositional)
    lines += _paired_table(methods, names, orig, compositional)
    lines += [
        "\n## Runtime (median / p90)\n",
        "| method | policy query [ms] | guidance per replan [ms] | simulator step [ms] |",
        "|---|---|---|---|",
    ]
    for m, cells in methods.items():
        eps = _episodes(cells)
        q = [e["query_ms_median"] for e in eps if e["query_ms_median"] is not None]
        g = [x for e in eps for x in e["guidance_ms"]]
        s = [e["sim_ms_per_step"] for e in eps]
        fmt = lambda v: f"{np.median(v):.2f} / {np.percentile(v, 90):.2f}" if v else "-"  # noqa: E731
        lines.append(f"| {m} | {fmt(q)} | {fmt(g)} | {fmt(s)} |")
    lines += [
        "\n![per-cell success](cells.png)\n",
        "![interventions](raster.png)\n",
        "![episode lengths](lengths.png)\n",
    ]
    lines += _videos(methods, names, out)
    _figures(methods, names, out)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _videos(methods: dict, names: list[str], out: Path) -> list[str]:
    """The rollout videos of the run (``bench --videos K``), by cell and method, with each outcome."""
    rows = [(c, m, e) for c in names for m in methods for e in methods[m][c]["episodes"] if e.get("video")]
    if not rows:
        return []
    lines = ["\n## Rollout videos\n", "| cell | method | trial | outcome | video |", "|---|---|---|---|---|"]
    for c, m, e in rows:
        video = Path(e["video"])
        link = video.relative_to(out) if video.is_relative_to(out) else video
        outcome = "success" if e["success"] else f"failure ({e.get('failure_stage') or '-'})"
        lines.append(f"| {c} | {m} | {e['trial']} | {outcome} | [{video.name}]({link}) |")
    return lines


HAND_BACK = ("no hand-back", "before grasp", "after grasp")


def _hand_back_table(methods: dict, comp: tuple[str, ...] = COMPOSITIONAL) -> list[str]:
    """Outcomes by the stage of the first hand-back (the replacement study's split), with grasp
    success (the object was lifted) and destination arrival (lifted and over the destination),
    over the compositional cells."""
    guided = [m for m in methods if m != "bare"]
    if not guided:
        return []
    lines = [
        "\n## Outcomes by first hand-back (compositional cells)\n",
        "Successes / episodes by where the first transport handed back; grasp success: the object was lifted; "
        "arrival: it was over its destination at the end or the goal held.\n",
        "| method | " + " | ".join(HAND_BACK) + " | grasp success | destination arrival | replans replaced |",
        "|---" * (len(HAND_BACK) + 4) + "|",
    ]
    for m in guided:
        eps = [e for a in comp for e in _episodes(methods[m], a)]
        if not eps:
            continue
        cols = []
        for stage in HAND_BACK:
            group = [e for e in eps if (e.get("first_hand_back") or "no hand-back") == stage]
            cols.append(f"{sum(e['success'] for e in group)}/{len(group)}")
        grasped = [e["success"] or e["failure_stage"] != "grasp" for e in eps]
        arrived = [e["success"] or e["failure_stage"] == "after arrival" for e in eps]
        replans = sum(len(e["timeline"]) for e in eps)
        replaced = sum(e.get("replaced_replans", 0) for e in eps)
        lines.append(
            f"| {m} | " + " | ".join(cols) + f" | {100 * np.mean(grasped):.1f}% | {100 * np.mean(arrived):.1f}% | "
            f"{100 * replaced / max(replans, 1):.1f}% |"
        )
    return lines


CLOSE_BESIDE = 0.02
"""[m] a close this far or farther outside the object's footprint is beside it. Within it, a
close with the TCP over the object's top is in the air: the scripted demonstrator closes
1.3-5.5 cm below the top of every training object."""
CLOSE_SITES = ("never closed", "over it, in the air", "beside it", "at it")


def _close_site(close: list | None) -> str:
    if close is None:
        return CLOSE_SITES[0]
    _, over, beyond = close
    if beyond > CLOSE_BESIDE:
        return CLOSE_SITES[2]
    return CLOSE_SITES[1] if over > 0 else CLOSE_SITES[3]


def _close_table(methods: dict, comp: tuple[str, ...] = COMPOSITIONAL) -> list[str]:
    """Where the hand last closed in the compositional episodes that failed at the grasp (the
    episode records' ``closes``): never, over the object in the air, beside it, or at it (closed
    there and did not lift it). Tells a grasp the policy closed in the wrong place from one the
    approach left out of reach."""
    rows = []
    for m, cells in methods.items():
        failed = [e for a in comp for e in _episodes(cells, a) if e["failure_stage"] == "grasp" and "closes" in e]
        if not failed:
            continue
        last = [e["closes"][-1] if e["closes"] else None for e in failed]
        sites = Counter(_close_site(c) for c in last)
        over = [c[1] for c in last if c is not None]
        height = f"{100 * np.median(over):.1f}" if over else "-"
        rows.append(f"| {m} | {len(failed)} | " + " | ".join(str(sites[k]) for k in CLOSE_SITES) + f" | {height} |")
    if not rows:
        return []
    return [
        "\n## Where the hand last closed (compositional episodes that failed at the grasp)\n",
        f"Read from the simulator at the step the gripper command turned to close: over the instructed object "
        f"(the TCP above its top, within {100 * CLOSE_BESIDE:.0f} cm of its footprint), beside it (farther out) "
        f"or at it (closed there and did not lift it).\n",
        "| method | failed at the grasp | " + " | ".join(CLOSE_SITES) + " | median height over the top [cm] |",
        "|---" * (len(CLOSE_SITES) + 3) + "|",
        *rows,
    ]


def _perception(m: str) -> bool:
    """A method grounded otherwise than by the simulator: the client's perception, or the
    proxy's own derivation for a client that sends no side channel (``reguide:zero``, also with
    other ids: ``reguide:zero+X1``)."""
    from .run import zero  # run imports this module

    return m == "reguide:perception" or m.startswith("reguide:perception=") or zero(m)


def _oracle_of(m: str) -> str:
    """The method a grounding method pairs with: the same ids with the simulator's side channel
    (``reguide:zero+X1`` -> ``reguide:X1``; ``reguide:zero`` -> ``reguide``)."""
    from .run import ZERO

    ids = [p for p in m.partition(":")[2].split("+") if p != ZERO and not p.startswith("perception")]
    return "reguide:" + "+".join(ids) if ids else "reguide"


def _grounding_table(methods: dict, names: list[str], out: Path,
                     comp: tuple[str, ...] = COMPOSITIONAL) -> list[str]:
    """The grounding appendix's table: ReGuide with oracle grounding against each perception
    method per composition axis (registration failures counted as failures), the paired
    difference on Comp. Avg. with its 95% paired bootstrap interval (pairs resampled within each
    axis), and perception's own figures: registration failures, the horizontal error of its
    estimates of the instructed referents over the episodes (measured against the simulator
    for the report), and the updates of the refinement; with a figure of those updates."""
    perceived = [m for m in methods if _perception(m) and _oracle_of(m) in methods]
    if not perceived:
        return []
    oracles = list(dict.fromkeys(_oracle_of(m) for m in perceived))   # each grounding method's oracle pair
    axes = [a for a in comp if _episodes(methods[oracles[0]], a)]
    lines = [
        "\n## Grounding: oracle against perception (ReGuide, compositional cells)\n",
        "Success per axis (%, 95% Wilson half-width), registration failures included.\n",
        "| grounding | " + " | ".join(axes) + " | Comp. Avg. |",
        "|---" * (len(axes) + 2) + "|",
    ]
    for m in (*oracles, *perceived):
        rates = [wilson(sum(e["success"] for e in _episodes(methods[m], a)), len(_episodes(methods[m], a)))[0]
                 for a in axes]
        if m in oracles:
            label = "oracle" if m == "reguide" else f"oracle ({m.partition(':')[2]})"
        else:
            label = m.replace("reguide:", "")
        lines.append(f"| {label} | " + " | ".join(_rate(_episodes(methods[m], a)) for a in axes)
                     + f" | {100 * np.mean(rates):.1f} |")
    lines += ["", "| perception method | difference to oracle on Comp. Avg. [points] | 95% paired bootstrap | "
              "perception only | oracle only | registration failures | estimate error p50 / p90 [mm] | "
              "wrist fixes taken / refused | arrival corrections (median) |", "|---" * 9 + "|"]
    shifts = {}
    for m in perceived:
        pairs = {a: [(o["success"], p["success"]) for c in names if methods[m][c]["axis"] == a
                     for o, p in zip(methods[_oracle_of(m)][c]["episodes"], methods[m][c]["episodes"])] for a in axes}
        d, lo, hi = paired_bootstrap(pairs)
        flat = [x for p in pairs.values() for x in p]
        eps = [e for a in axes for e in _episodes(methods[m], a)]
        errors = [x for e in eps for x in e.get("estimate_errors_m") or []]
        updates = [u for e in eps for u in e.get("updates") or []]
        wrist = [u for u in updates if u[1] == "wrist"]
        arrival = [u[2] for u in updates if u[1] == "arrival"]
        shifts[m] = [u[2] for u in updates if u[3]]
        err = f"{1e3 * np.median(errors):.1f} / {1e3 * np.percentile(errors, 90):.1f}" if errors else "-"
        arrived = f"{len(arrival)} ({1e3 * np.median(arrival):.1f} mm)" if arrival else "0"
        lines.append(
            f"| {m} | {100 * d:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | {sum(1 for o, p in flat if p and not o)} | "
            f"{sum(1 for o, p in flat if o and not p)} | {sum(e['failure_stage'] == 'registration' for e in eps)} | "
            f"{err} | {sum(u[3] for u in wrist)} / {sum(not u[3] for u in wrist)} | {arrived} |")
    if any(shifts.values()):
        fig, ax = plt.subplots(figsize=(6, 3))
        for m, v in shifts.items():
            if v:
                ax.hist(1e3 * np.asarray(v), bins=40, range=(0, 100), histtype="step", label=m)
        ax.set_xlabel("update of an estimate [mm] (wrist fixes taken, arrival corrections)")
        ax.set_ylabel("updates")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "grounding.png", dpi=110)
        plt.close(fig)
        lines.append("\n![updates of the perception estimates](grounding.png)\n")
    return lines


def _paired_table(methods: dict, names: list[str], orig: str, comp: tuple[str, ...] = COMPOSITIONAL) -> list[str]:
    """Every other guided method of the run (an ablation, a mechanism beyond the paper, a
    replacement) paired against ``reguide``, the paper's method, episode by episode (same cell,
    same trial): the difference on Comp. Avg. with its 95% paired bootstrap interval (pairs
    resampled within each axis), the episodes won and lost on the compositional cells with
    McNemar's exact p, and the same count on Orig."""
    others = [m for m in methods if m.startswith("reguide:") and not _perception(m)]
    if "reguide" not in methods or not others:
        return []
    axes = [a for a in comp if _episodes(methods["reguide"], a)]

    def pairs(m: str, axis: str) -> list[tuple[bool, bool]]:
        return [(a["success"], b["success"]) for c in names if c in methods[m] and methods[m][c]["axis"] == axis
                for a, b in zip(methods["reguide"][c]["episodes"], methods[m][c]["episodes"])]

    lines = ["\n## Paired against the paper's method (`reguide`)\n",
             "Episodes pair by cell and trial (the same initial state).\n",
             "| method | Comp. Avg. difference [points] | 95% paired bootstrap | compositional won / lost | McNemar p "
             f"| {orig} won / lost |", "|---|---|---|---|---|---|"]
    for m in others:
        by_axis = {a: pairs(m, a) for a in axes}
        d, lo, hi = paired_bootstrap(by_axis)
        flat = [x for p in by_axis.values() for x in p]
        won, lost = sum(b and not a for a, b in flat), sum(a and not b for a, b in flat)
        o = pairs(m, orig)
        o_won, o_lost = sum(b and not a for a, b in o), sum(a and not b for a, b in o)
        lines.append(f"| {m} | {100 * d:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | {won} / {lost} | "
                     f"{mcnemar(won, lost):.2g} | {o_won} / {o_lost} |")
    return lines


def _by_axis(methods: dict, names: list[str]) -> list[tuple[str, list[str]]]:
    """The cells in report order, grouped by their axis: [(axis, [cell, ...]), ...]."""
    first = next(iter(methods.values()))
    groups: list[tuple[str, list[str]]] = []
    for c in names:
        if groups and groups[-1][0] == first[c]["axis"]:
            groups[-1][1].append(c)
        else:
            groups.append((first[c]["axis"], [c]))
    return groups


def _marks(e: dict) -> list[str]:
    """Each replan of an episode: the trigger of its transport, or "" (runs recorded before
    triggers were: "transport" for every transport replan)."""
    return e.get("triggers") or ["transport" if mode == "transport" else "" for mode in e["timeline"]]


def _figures(methods: dict, names: list[str], out: Path) -> None:
    """cells.png: success per cell and method with its 95% Wilson interval, cells grouped by axis;
    raster.png: each guided episode's replans under transport, coloured by the mechanism that
    triggered them, episodes grouped by cell; lengths.png: guided minus bare steps."""
    groups = _by_axis(methods, names)
    fig, ax = plt.subplots(figsize=(max(8, 0.45 * len(names)), 3.8))
    width = 0.8 / len(methods)
    for k, (m, cells) in enumerate(methods.items()):
        rates = np.array([cells[c]["successes"] / max(cells[c]["trials"], 1) for c in names])
        bounds = np.array([wilson_bounds(cells[c]["successes"], cells[c]["trials"]) for c in names]).reshape(-1, 2)
        ax.bar(np.arange(len(names)) + k * width, rates, width, label=m,
               yerr=np.clip([rates - bounds[:, 0], bounds[:, 1] - rates], 0, None), capsize=1.5,
               error_kw={"elinewidth": 0.7, "alpha": 0.7})
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, fontsize=8)
    start = 0
    for k, (axis, cells_of) in enumerate(groups):
        if start:
            ax.axvline(start - 0.5 + 0.4 - width / 2, color="0.6", lw=0.6)
        narrow = len(cells_of) < 3   # a narrow group's name goes one line up from its neighbour's
        ax.text(start + (len(cells_of) - 1) / 2 + 0.4 - width / 2, 1.03 + 0.06 * (narrow and k % 2), axis,
                ha="center", fontsize=6 if narrow else 7, transform=ax.get_xaxis_transform())
        start += len(cells_of)
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("success rate (95% Wilson)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "cells.png", dpi=120)
    plt.close(fig)

    guided = [m for m in methods if m != "bare"]
    rows = sum(len(methods[guided[0]][c]["episodes"]) for c in names) if guided else 0
    fig, axes = plt.subplots(1, max(len(guided), 1), figsize=(5.5 * max(len(guided), 1), min(12, 3 + 0.015 * rows)),
                             squeeze=False)
    found = sorted({t for m in guided for c in names for e in methods[m][c]["episodes"] for t in _marks(e) if t})
    colour = {t: plt.cm.tab10(i % 10) for i, t in enumerate(found)}
    for ax, m in zip(axes[0], guided):
        row, ticks = 0, []
        for c in names:
            eps = methods[m][c]["episodes"]
            ticks.append((row + (len(eps) - 1) / 2, c))
            for e in eps:
                marks = _marks(e)
                for t in set(marks) - {""}:
                    xs = [i for i, mark in enumerate(marks) if mark == t]
                    ax.scatter(xs, [row] * len(xs), s=3, color=colour[t], label=t)
                row += 1
            ax.axhline(row - 0.5, color="0.85", lw=0.4)
        ax.set_yticks([y for y, _ in ticks], [c for _, c in ticks], fontsize=6)
        ax.invert_yaxis()
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        if unique:
            ax.legend(unique.values(), unique.keys(), fontsize=6, markerscale=3, loc="lower right", title="trigger",
                      title_fontsize=6)
        ax.set_title(f"{m}: replans under transport", fontsize=9)
        ax.set_xlabel("replan")
    fig.tight_layout()
    fig.savefig(out / "raster.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    if "bare" in methods:
        for m in guided:
            diff = [
                g["steps"] - b["steps"]
                for c in names
                for b, g in zip(methods["bare"][c]["episodes"], methods[m][c]["episodes"])
            ]
            ax.hist(diff, bins=30, alpha=0.6, label=m)
    ax.set_xlabel("steps (guided - bare), paired trials")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "lengths.png", dpi=120)
    plt.close(fig)
