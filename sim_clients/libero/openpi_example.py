"""openpi's unmodified ``examples/libero/main.py`` through a proxy with ``--client libero-openpi``:
the side channel the proxy derived (its trace) held against the simulator's, episode by episode
(``docs/results/derived-grounding/libero-openpi-example/run.sh``).

    python -m sim_clients.libero.openpi_example truth --suite libero_spatial --trials 2 --out truth.json
    python -m sim_clients.libero.openpi_example report --trace TRACE.jsonl --truth truth.json > report.md

``truth`` (LIBERO's environment) replays what the example does before its first request, for each
task of the suite and each of its first `trials` initial states: LIBERO's reset, the stored state,
10 idle steps; and reads the task's goal (object, destination) and their boxes. openpi's example
seeds NumPy once and LIBERO samples the fixtures' placement (a few mm) at each reset, which the
stored state does not hold, so the replay's fixtures may stand a few mm from the example's.

``report`` cuts the proxy's trace of the example's one connection into its derived episodes, pairs
them in order with the example's episodes (task by task, trial by trial), and tabulates: why each
episode began (``connection``, ``prompt``, ``jump``), whether the instruction's clause resolved to
instances of the goal's object type and destination class, and the horizontal error of the first
registration of each against the simulator.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .derived_report import cm, described

IDLE_STEPS = 10
"""openpi's example waits this many steps with its dummy action before its first request."""


def truth(suite: str, trials: int) -> list[dict]:
    from libero.libero import benchmark, get_libero_path

    from .world import IDLE, LiberoWorld

    tasks = benchmark.get_benchmark_dict()[suite]()
    out = []
    for i in range(tasks.n_tasks):
        task = tasks.get_task(i)
        states = tasks.get_task_init_states(i)
        world = LiberoWorld(Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file)
        try:
            for trial in range(trials):
                world.reset(states[trial], 7)
                for _ in range(IDLE_STEPS):
                    world.step(IDLE)
                clauses = [{"object": c["object"], "destination": c["destination"],
                            "object_type": world.category.get(c["object"]),
                            "destination_class": world.category.get(c["destination"].split("/")[0]),
                            "object_xy": [round(float(v), 4) for v in world.box(c["object"])[0][:2]],
                            "destination_xy": [round(float(v), 4) for v in world.box(c["destination"])[0][:2]]}
                           for c in world.clauses()]
                out.append({"task": i, "trial": trial, "instruction": task.language, "clauses": clauses})
        finally:
            world.close()
    return out


def episodes(trace: list[dict]) -> list[dict]:
    """Per derived episode, in order: its id, why it began, its first registration (``derived``)
    with the instructed object's type, and the reasons its requests were not guided."""
    out: dict[str, dict] = {}
    for r in trace:
        e = r.get("derived_episode")
        if e is None:
            continue
        ep = out.setdefault(e, {"episode": e, "boundary": r.get("boundary"), "derived": None, "type": None,
                                "causes": {}})
        if ep["derived"] is None and r.get("derived"):
            ep["derived"], ep["type"] = r["derived"], r.get("type")
        elif not r.get("derived"):
            ep["causes"][r.get("cause")] = ep["causes"].get(r.get("cause"), 0) + 1
    return list(out.values())


def _type(name: str) -> str:
    return name.rsplit("-", 1)[0].split("/")[0]   # LABEL-K (and a region's LABEL-K/REGION): the label


def pair(eps: list[dict], expected: list[dict]) -> tuple[list[tuple[dict, dict | None]], int]:
    """Each of the example's episodes with the derived episode that began at its start (None
    where the proxy saw no boundary there), and how many derived episodes began inside one of
    the example's: a derived episode begun by the connection or a prompt is the next task's
    first trial, one begun by a jump the same task's next trial."""
    out: list[tuple[dict, dict | None]] = []
    extra, i = 0, -1
    for got in eps:
        why = (got["boundary"] or "").split(" ")[0]   # "jump 0.312 m"
        if why == "jump":
            j = i + 1 if i + 1 < len(expected) and expected[i + 1]["trial"] > 0 else None
        else:
            j = next((k for k in range(i + 1, len(expected)) if expected[k]["trial"] == 0), None)
        if j is None:
            extra += 1
            continue
        out += [(expected[k], None) for k in range(i + 1, j)] + [(expected[j], got)]
        i = j
    return out + [(expected[k], None) for k in range(i + 1, len(expected))], extra


def report(trace: list[dict], expected: list[dict]) -> str:
    eps = episodes(trace)
    pairs, extra = pair(eps, expected)
    lines = ["# openpi's LIBERO example through a proxy with `--client libero-openpi`", "",
             f"{len(expected)} episodes of the example, {len(eps)} episodes the proxy derived from its one "
             "connection, paired by why each began (a prompt: the next task; a jump: the same task's next "
             "trial). Per episode: why the proxy began it; the clause's referents as first registered "
             "(their labels) against the goal's object type and destination class; the horizontal error of "
             "that registration [cm].", "",
             "| task | trial | began because | object (goal's type) | destination (goal's class) | error object / "
             "destination, cm | not guided because |", "|---|---|---|---|---|---|---|"]
    errors, right, missed = [], 0, []
    for want, got in pairs:
        if got is None:
            missed.append(f"{want['task']}/{want['trial']}")
            lines.append(f"| {want['task']} | {want['trial']} | no boundary: the previous episode goes on | - | - "
                         "| - | |")
            continue
        c = want["clauses"][0]
        first = (described(got["derived"]) or [None])[0]
        cause = max(got["causes"], key=got["causes"].get) if got["causes"] and not first else ""
        if first:
            obj, obj_xy, dest, dest_xy = first
            obj_type = got["type"] or _type(obj)   # an unlabelled instance fitted again as the type keeps its name
            right += obj_type == c["object_type"] and _type(dest) == c["destination_class"]
            e = (float(np.linalg.norm(obj_xy - c["object_xy"])), float(np.linalg.norm(dest_xy - c["destination_xy"])))
            errors += e
            cells = (f"{obj_type} ({c['object_type']})", f"{_type(dest)} ({c['destination_class']})",
                     f"{100 * e[0]:.1f} / {100 * e[1]:.1f}")
        else:
            cells = ("-", "-", "-")
        lines.append(f"| {want['task']} | {want['trial']} | {got['boundary']} | {cells[0]} | {cells[1]} | {cells[2]} | "
                     f"{cause} |")
    n = len(expected) - len(missed)
    summary = [f"- Episode boundaries as the example's: {n} of {len(expected)} (the first by the connection, a new "
               "task by its prompt, a task's next trial by the jump of the state); missed: "
               f"{', '.join(missed) or 'none'}; begun inside one of the example's: {extra}.",
               f"- Referents of the goal's object type and destination class: {right} of {n}.",
               f"- Registration of those referents, median / p90: {cm(errors)} cm ({len(errors)} referents)."]
    return "\n".join(lines[:4] + ["## Summary", "", *summary, ""] + lines[4:]) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_clients.libero.openpi_example", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("truth")
    t.add_argument("--suite", default="libero_spatial")
    t.add_argument("--trials", type=int, default=1)
    t.add_argument("--out", type=Path, required=True)
    r = sub.add_parser("report")
    r.add_argument("--trace", type=Path, required=True, help="the proxy's trace of the example's session")
    r.add_argument("--truth", type=Path, required=True)
    args = p.parse_args(argv)
    if args.command == "truth":
        args.out.write_text(json.dumps(truth(args.suite, args.trials), indent=1) + "\n")
    else:
        trace = [json.loads(line) for line in args.trace.read_text().splitlines() if line.strip()]
        sys.stdout.write(report(trace, json.loads(args.truth.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
