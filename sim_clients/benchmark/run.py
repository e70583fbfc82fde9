"""Running the paired benchmark: the backbone server and one proxy per guided method in their
own processes, episodes in worker processes, results as JSON.

A method is ``bare`` (the client straight to the backbone, no side channel) or ``reguide``
(through the proxy with the paper-exact method, ``--beyond none``, whatever the proxy's own
default), ``reguide:ABL`` for an ablation (``A1``..``A6``, or a
comma-free ``+`` list such as ``A1+A6``), ``reguide:X1`` for the paper's method with a mechanism
beyond it switched on (`proxy.guidance.beyond`),
``reguide:replace=default`` / ``reguide:replace=hold`` for the hand-back replacement study
(`proxy.guidance.replacement`; ``+`` joins these three kinds, e.g. ``replace=default+X1+X2``), or ``reguide:perception``
(``reguide:perception=SPEC`` for a detector other than ``geometric``: ``oracle-seg``,
``grounding-dino:DIR``, ``owlv2:DIR``): the full method with the side channel from the
perception grounding (`perception.PerceivedScene`) instead of the simulator, its proxy's
horizontal tolerances floored by `BenchConfig.tolerance_floor`; or ``reguide:zero``: the full
method for a client that sends only openpi's keys (no side channel at all), the proxy deriving
it from the images, the state and the prompt (``--client reguide-sim``, its fitted segmenter
or `BenchConfig.detector`).

Episodes run in a pool of local worker processes, or, with ``ray`` set, as tasks on a Ray
cluster (``"local"`` starts a Ray instance on this machine; an address joins a running
cluster, whose workers must reach the servers at ``serve_host``). Ray is optional.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from proxy.procs import start_proxy

from ..backbones import serve
from ..cell_files import load as load_cells
from ..cells import Cell, get_cell, select
from ..episode import EpisodeConfig, run_episode
from ..errors import SimInputError
from ..loop import EpisodeRecord, read_log, summarised
from ..progress import bar
from ..provenance import provenance
from .report import collect


@dataclass(frozen=True, kw_only=True)
class BenchConfig:
    checkpoint: Path | None          # None only for the habitual diagnostic, which has none
    stats: Path
    cells: str = "all"
    trials: int = 50
    methods: tuple[str, ...] = ("bare", "reguide")
    chunk: int = 10
    replan_steps: int = 5
    workers: int = 2
    out: Path = Path("out/bench")
    max_steps: int = 520
    backbone: str = "vinn"
    ray: str | None = None           # None: local worker processes; "local" or a Ray address
    serve_host: str = "127.0.0.1"    # where the backbone and the proxies listen (and are reached)
    resume: bool = False             # keep the episodes already in out/episodes.jsonl, run the rest
    cells_file: Path | None = None   # cells defined in a file (`cell_files`) instead of the built-in ones
    tolerance_floor: float | None = None   # [m] the perception methods' proxies: --tolerance-floor
    refine: bool = True              # perception methods: wrist refinement and arrival correction
    detector: Path | None = None     # reguide:zero: the proxy's fitted segmenter (default: the preset's own)
    videos: int = 0                  # rollout videos of the first K trials of each cell and method (OUT/videos/)
    traces: bool = False             # the guided methods' proxies write a trace per session (OUT/traces/METHOD/)


SAME_RUN = ("checkpoint", "stats", "chunk", "replan_steps", "max_steps", "backbone", "cells_file", "tolerance_floor",
            "refine", "detector")
"""What must agree for the episodes of an interrupted run to be kept by --resume."""


def proxy_flags(method: str) -> list[str]:
    """The proxy options of a guided method (see the module docstring); a bad one is refused
    before anything starts."""
    from proxy.guidance.ablations import Ablations
    from proxy.guidance.beyond import Beyond
    from proxy.guidance.replacement import MODES

    name, _, variant = method.partition(":")
    if name != "reguide" or (":" in method and not variant):
        raise SimInputError(f"method {method!r}: choose bare, reguide, reguide:A1..A6, reguide:X1..X4, "
                            "reguide:replace=default|hold, reguide:perception[=SPEC] or reguide:zero")
    paper = ["--beyond", "none"]   # a proxy's own default would be no paper-exact method
    if variant == "" or perception(method):   # perception: the full method, grounded by perception (the client's)
        return paper
    parts = variant.split("+")   # zero, replace=MODE, ablation ids and beyond-paper ids, in any order
    client = ["--client", "reguide-sim"] if ZERO in parts else []   # the proxy derives the side channel
    parts = [p for p in parts if p != ZERO]
    replace = [p.split("=", 1)[1] for p in parts if p.startswith("replace=")]
    beyond = [p for p in parts if p.upper().startswith("X")]
    ablation = [p for p in parts if p not in beyond and not p.startswith("replace=")]
    if len(replace) > 1 or any(m not in MODES[1:] for m in replace):
        raise SimInputError(f"method {method!r}: replace= takes {' or '.join(MODES[1:])}, once")
    try:
        Beyond.parse(",".join(beyond))
        Ablations.parse(",".join(ablation))
    except ValueError as exc:
        raise SimInputError(f"method {method!r}: {exc}") from None
    return (client + (["--replace", replace[0]] if replace else [])
            + (["--ablation", ",".join(ablation)] if ablation else [])
            + (["--beyond", ",".join(beyond)] if beyond else paper))


ZERO = "zero"
"""The method variant of a client that sends no side channel (``reguide:zero``; with other ids,
``reguide:zero+X1``)."""


def zero(method: str) -> bool:
    """The method's client sends no side channel: the proxy derives it (``zero`` among its ids)."""
    return ZERO in method.partition(":")[2].split("+")


def perception(method: str) -> str | None:
    """The episode grounding ``perception:SPEC`` of a perception method, else None; an unknown
    detector is refused before anything starts."""
    from perception import GroundingError
    from perception.detect import GEOMETRIC, SPECS, kind

    variant = method.partition(":")[2]
    if variant != "perception" and not variant.startswith("perception="):
        return None
    spec = variant.partition("=")[2] or GEOMETRIC
    try:
        kind(spec)
    except GroundingError:
        raise SimInputError(f"method {method!r}: the detector is one of {', '.join(SPECS)}") from None
    return f"perception:{spec}"


def _config(cfg: BenchConfig) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()}


def _resumed(cfg: BenchConfig, log: Path) -> list[EpisodeRecord]:
    """The episodes an earlier run of the same configuration logged (a torn last line is
    dropped); without --resume, none, and the log starts afresh."""
    if not cfg.resume or not log.exists():
        log.write_text(json.dumps({"config": _config(cfg)}) + "\n")
        return []
    lines = log.read_text().splitlines()
    header = json.loads(lines[0])["config"] if lines else {}
    now = _config(cfg)
    changed = [k for k in SAME_RUN if header.get(k) != now[k]]
    if changed:
        raise SimInputError(f"--resume: {log} was written with other {', '.join(changed)} "
                         f"({', '.join(f'{k}={header.get(k)!r}' for k in changed)}); use another --out")
    records = read_log(log, skip=1)
    with log.open("w") as f:  # rewrite without a torn line
        f.write(lines[0] + "\n" + "".join(json.dumps(r) + "\n" for r in records))
    return records


def _episode(job: tuple) -> EpisodeRecord:
    method, url, grounding, cell_name, trial, replan, max_steps, cells_file, diagnostic, refine, video = job
    cell = load_cells(Path(cells_file))[cell_name] if cells_file else get_cell(cell_name)
    record = run_episode(EpisodeConfig(server=url, replan_steps=replan, grounding=grounding, max_steps=max_steps,
                                       diagnostic=diagnostic, refine=refine, video=video), cell,
                         trial)
    return summarised(record, method)


def _episodes(cfg: BenchConfig, jobs: list[tuple]) -> Iterator[EpisodeRecord]:
    """Each job's record as it finishes: from local worker processes, or from Ray tasks."""
    if cfg.ray is None:
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            yield from pool.imap_unordered(_episode, jobs)
        return
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'reguide[ray]' (or pip install ray)") from None
    started = not ray.is_initialized()
    if started:
        local = cfg.ray == "local"
        ray.init(address=None if local else cfg.ray, num_cpus=cfg.workers if local else None,
                 include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_episode)
        pending = [task.remote(j) for j in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def run(cfg: BenchConfig) -> dict:
    """Run every (method, cell, trial) once; write and return ``results.json``'s content."""
    if cfg.methods != ("bare",) and not Path(cfg.stats).is_file():
        raise SimInputError(f"--stats {cfg.stats}: no such file (reguide-stats mine writes one)")
    cells: list[Cell] = select(cfg.cells, load_cells(cfg.cells_file) if cfg.cells_file else None)
    flags = {m: proxy_flags(m) for m in cfg.methods if m != "bare"}
    from perception.detect import CHECKPOINTS, kind, make

    for m in flags:
        spec = (perception(m) or "").partition(":")[2]
        if spec and kind(spec) in CHECKPOINTS:
            make(spec)   # a checkpoint folder that does not load fails before anything starts
    cfg.out.mkdir(parents=True, exist_ok=True)
    origin = provenance(stats=cfg.stats, checkpoint=cfg.checkpoint, detector=cfg.detector, cells_file=cfg.cells_file)
    with ExitStack() as stack:
        backbone = stack.enter_context(serve(cfg.backbone, cfg.chunk, cfg.checkpoint, cfg.serve_host)).wait_healthy(120)
        urls = {}
        for method in cfg.methods:
            if method == "bare":
                urls[method] = (backbone.url, False)
                continue
            extra = ["--stats", str(cfg.stats), "--replan-steps", str(cfg.replan_steps)] + flags[method]
            grounding = perception(method)
            derived = zero(method)
            if (grounding or derived) and cfg.tolerance_floor is not None:
                extra += ["--tolerance-floor", str(cfg.tolerance_floor)]
            if derived:
                extra += ["--grounding-workers", str(max(cfg.workers, 1))]
                extra += ["--detector", f"fitted:{cfg.detector}"] if cfg.detector is not None else []
            if cfg.traces:
                extra += ["--trace-dir", str(cfg.out / "traces" / method.replace(":", "-"))]
            proxy = stack.enter_context(start_proxy([backbone.url] * max(cfg.workers, 1), host=cfg.serve_host,
                                                    extra=extra))
            urls[method] = (proxy.url, False if derived else grounding or True)
        cells_file = str(cfg.cells_file) if cfg.cells_file else None
        diagnostic = cfg.backbone == "habitual"  # it reads the simulator's state (diagnostic/state)
        jobs = [(m, urls[m][0], urls[m][1], c.name, t, cfg.replan_steps, cfg.max_steps, cells_file, diagnostic,
                 cfg.refine, str(cfg.out / "videos" / f"{m.replace(':', '-')}-{c.name}-{t}.mp4") if t < cfg.videos
                 else None)
                for c in cells for t in range(cfg.trials) for m in cfg.methods]
        log = cfg.out / "episodes.jsonl"
        wanted = {(j[0], j[3], j[4]) for j in jobs}
        records = [r for r in _resumed(cfg, log) if (r["method"], r["cell"], r["trial"]) in wanted]
        kept = {(r["method"], r["cell"], r["trial"]) for r in records}
        todo = [j for j in jobs if (j[0], j[3], j[4]) not in kept]
        if records:
            print(f"resuming: {len(records)} of {len(jobs)} episodes kept from {log}", file=sys.stderr)
        wins = Counter()
        for r in records:
            wins[r["method"]] += r["success"]
        start = time.time()
        with log.open("a") as out, bar(len(jobs), "episodes", initial=len(records)) as shown:
            for r in _episodes(cfg, todo):
                out.write(json.dumps(r) + "\n")
                out.flush()
                records.append(r)
                wins[r["method"]] += r["success"]
                done = Counter(x["method"] for x in records)
                shown.set_postfix_str(", ".join(f"{m} {wins[m]}/{done[m]}" for m in cfg.methods), refresh=False)
                shown.update()
    results = {"config": _config(cfg), "wall_s": round(time.time() - start, 1), "resumed": len(kept),
               "provenance": origin,   # as the run began: the code its servers started with
               "methods": collect(records, list(cfg.methods), [(c.name, c.axis) for c in cells])}
    (cfg.out / "results.json").write_text(json.dumps(results))
    return results
