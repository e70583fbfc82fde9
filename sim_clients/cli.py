"""``reguide-sim``: record demonstrations, list composition cells, run episodes.

    reguide-sim record --tasks train --demos 50 --out demos.hdf5 [--images]
    reguide-sim cells [--json] [--write-states] [--file my_cells.json]
    reguide-sim run --server ws://HOST:PORT --cell NAME --trials K --replan-steps H [--no-grounding]
    reguide-sim speed [--cell A1] [--steps 2000] [--replan-steps 5]
    reguide-sim train-backbone --backbone vinn --demos 50 --out vinn.npz
    reguide-sim train-backbone --backbone visuomotor --demos 50 --out visuomotor/ [--resume] [--device cuda]
    reguide-sim serve-backbone --backbone vinn --checkpoint vinn.npz --chunk 10 --port 8000
    reguide-sim bench --backbone habitual --stats stats.json --trials 20   (the diagnostic: no checkpoint)
    reguide-sim backbone-speed --checkpoint visuomotor/ [--queries 200]
    reguide-sim backbone-probe --checkpoint visuomotor/ [--cells O4,O7]   (does it go where the object is?)
    reguide-sim compare RUN_A RUN_B [-o comparison.md]   (two bench folders, episode by episode)
    reguide-sim fit-detector DEMOS --out DIR   (the segmenter the proxy's --client derivation registers with)
    reguide-sim registration --stats STATS --out DIR   (that derivation's grounding of every cell's first states)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from proxy.options import add_arguments, from_args

from .backbones.visuomotor.recipe import TrainConfig

BACKBONES = ("vinn", "bc", "visuomotor", "habitual")
TRAINED = ("vinn", "bc", "visuomotor")
"""The backbones built from demonstrations; `habitual` is the diagnostic model of the
hypothesis (`backbones.habitual`), scripted on the simulator's state."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reguide-sim", description="ReGuide's MuJoCo benchmark world")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record scripted demonstrations of training tasks")
    r.add_argument("--tasks", default="train", help="'train' or a comma list of task names")
    r.add_argument("--demos", type=int, default=50, help="demonstrations per task")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--images", action="store_true", help="store both camera images (large)")
    r.add_argument("--keep-failures", action="store_true", help="also store demonstrations that failed")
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
    e = sub.add_parser("run", help="run episodes of a cell against an openpi server or the proxy")
    e.add_argument("--server", required=True, help="ws://HOST:PORT")
    e.add_argument("--cell", required=True, help="cell name, axis letter or 'all'")
    e.add_argument(
        "--cells-file", type=Path, default=None, help="take the cells from this file (reguide-sim cells --file)"
    )
    e.add_argument("--trials", type=int, default=1)
    e.add_argument("--first-trial", type=int, default=0)
    e.add_argument("--replan-steps", type=int, default=5)
    e.add_argument("--max-steps", type=int, default=520)
    e.add_argument("--no-grounding", action="store_true", help="send no reguide/* keys (bare runs)")
    e.add_argument("--grounding", default="oracle", metavar="oracle|perception:SPEC",
                   help="where the reguide/* keys come from: the simulator (oracle) or the perception grounding "
                        "with detector SPEC (geometric, oracle-seg, grounding-dino:DIR, owlv2:DIR)")
    e.add_argument("--no-refine", action="store_true",
                   help="perception: register once from the agent view, no wrist refinement or arrival correction")
    e.add_argument("--api-key", default=None)
    e.add_argument("--out", type=Path, default=None, help="JSON lines file (default: stdout)")
    t = sub.add_parser("train-backbone", help="build a stand-in backbone from the training demonstrations")
    t.add_argument("--backbone", choices=TRAINED, default="vinn")
    t.add_argument("--epochs", type=int, default=None, help="training epochs (default: bc 60, visuomotor 10)")
    t.add_argument("--tasks", default="train")
    t.add_argument("--demos", type=int, default=50, help="demonstrations per task (the seeds of `record`)")
    t.add_argument("--perturbed-demos", type=int, default=None, metavar="N",
                   help="visuomotor: also N perturbed demonstrations a task (DART: disturbed executions labelled "
                        "with the demonstrator's corrections; default as many as --demos, 0 for none)")
    t.add_argument("--perturbed-spread", type=float, default=3.0, metavar="S",
                   help="visuomotor: the perturbed demonstrations start from placements that jitter S times the "
                        "task's own (wider initial states make the object's position matter more than habit)")
    t.add_argument("--perturbed-scale", type=float, default=0.6, metavar="K",
                   help="visuomotor: std of the perturbed demonstrations' kicks, action units (0.6 is 30 mm; DART "
                        "sizes them to the learner's own errors)")
    t.add_argument("--horizon", type=int, default=16, help="longest chunk it will be asked for")
    t.add_argument("--out", type=Path, required=True, help="checkpoint file (vinn, bc) or folder (visuomotor)")
    t.add_argument("--image-size", type=int, default=96, help="visuomotor: image resolution [px]")
    add_arguments(t, TrainConfig)
    t.add_argument("--workers", type=int, default=2, help="visuomotor: processes rendering the training set")
    t.add_argument("--resume", action="store_true", help="visuomotor: continue the run saved in --out")
    t.add_argument("--init", type=Path, default=None, metavar="DIR",
                   help="visuomotor: start from the model saved in DIR (fine-tuning; a fresh optimiser and schedule)")
    v = sub.add_parser("serve-backbone", help="serve a backbone with openpi's WebsocketPolicyServer")
    v.add_argument("--backbone", choices=BACKBONES, default="vinn")
    v.add_argument("--checkpoint", type=Path, default=None, help="the trained backbone (not for habitual)")
    v.add_argument("--chunk", type=int, default=10)
    v.add_argument("--k", type=int, default=4, help="vinn: neighbours averaged")
    v.add_argument("--device", default="cpu", help="visuomotor: torch device (cpu, cuda)")
    v.add_argument("--threads", type=int, default=1, help="visuomotor: torch threads on the CPU")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)
    m = sub.add_parser("bench", help="the paired compositional benchmark: backbone, proxy, episodes, report")
    m.add_argument("--backbone", choices=BACKBONES, default="vinn")
    m.add_argument("--checkpoint", type=Path, default=None, help="the trained backbone (not for habitual)")
    m.add_argument("--stats", type=Path, required=True)
    m.add_argument("--chunk", type=int, default=10)
    m.add_argument("--replan-steps", type=int, default=5)
    m.add_argument("--cells", default="all")
    m.add_argument(
        "--cells-file", type=Path, default=None, help="take the cells from this file (reguide-sim cells --file)"
    )
    m.add_argument("--trials", type=int, default=50)
    m.add_argument("--methods", default="bare,reguide",
                   help="bare, reguide, reguide:A1, reguide:perception, reguide:perception=oracle-seg ... (comma list)")
    m.add_argument("--tolerance-floor", type=float, default=None, metavar="M",
                   help="perception methods: the proxy floors horizontal tolerances at M [m] (the grounding's p90 "
                        "horizontal error)")
    m.add_argument("--no-refine", action="store_true",
                   help="perception methods: register once, no wrist refinement or arrival correction")
    m.add_argument("--detector", type=Path, default=None, metavar="DIR",
                   help="reguide:zero: the proxy's fitted segmenter (default: the reguide-sim preset's own)")
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--max-steps", type=int, default=520)
    m.add_argument("--out", type=Path, default=Path("out/bench"))
    m.add_argument("--ray", metavar="ADDRESS", help="run the episodes as Ray tasks: 'local' or a cluster address")
    m.add_argument(
        "--serve-host",
        default="127.0.0.1",
        help="address the backbone and proxies listen on (one the Ray workers reach)",
    )
    m.add_argument(
        "--resume",
        action="store_true",
        help="keep the episodes an interrupted run logged in OUT/episodes.jsonl, run the rest",
    )
    q = sub.add_parser(
        "backbone-speed",
        help="the visuomotor backbone's figures: inference per chunk on one core, checkpoint size, training time",
    )
    q.add_argument("--checkpoint", type=Path, required=True)
    q.add_argument("--queries", type=int, default=200)
    q.add_argument("--cell", default="O1", help="cell whose rendered observations are fed")
    pr = sub.add_parser("backbone-probe", help="the visuomotor backbone's closed-loop localisation probes: does it "
                                               "follow a displaced object, does it correct an offset approach")
    pr.add_argument("--checkpoint", type=Path, required=True)
    pr.add_argument("--cells", default="O1,O2,O3,O4,O5,O6,O7,O8")
    pr.add_argument("--trials", type=int, default=3, help="stored initial states per cell")
    pr.add_argument("--shift", type=float, default=0.02, help="displacement and offset [m]")
    pr.add_argument("--steps", type=int, default=10, help="control steps the policy runs after each")
    pr.add_argument("--reference", action="store_true",
                    help="also a row per cell for the demonstrator itself (what imitation should read)")
    k = sub.add_parser("compare", help="two bench runs compared episode by episode (same method, cell, trial)")
    k.add_argument("a", type=Path, help="a folder `bench --out` wrote")
    k.add_argument("b", type=Path)
    k.add_argument("-o", "--out", type=Path, default=None, help="also write the comparison (markdown) here")
    fd = sub.add_parser("fit-detector", help="fit the proxy's segmenter on the demonstrations (for --client)")
    fd.add_argument("demos", type=Path, help="the demonstrations the statistics are mined from (reguide-sim record)")
    fd.add_argument("--out", type=Path, required=True, help="the segmenter's folder")
    fd.add_argument("--client", default="reguide-sim", help="the client profile whose base camera sees the frames")
    fd.add_argument("--per-task", type=int, default=25, help="demonstrations of each task to fit on")
    fd.add_argument("--frames", type=int, default=4, help="frames of each demonstration, the first included")
    fd.add_argument("--epochs", type=int, default=20)
    rg = sub.add_parser("registration", help="the proxy's derived grounding (--client reguide-sim) of every cell's "
                                             "first states, against the simulator")
    rg.add_argument("--stats", type=Path, required=True, help="the statistics the proxy runs with (its vocabulary)")
    rg.add_argument("--detector", type=Path, default=None, metavar="DIR", help="a fitted segmenter (default: the "
                                                                                 "preset's own)")
    rg.add_argument("--cells", default="all")
    rg.add_argument("--trials", type=int, default=10)
    rg.add_argument("--out", type=Path, required=True)
    gr = sub.add_parser("grounding", help="the perception grounding of one episode's first scene, drawn")
    gr.add_argument("--cell", required=True, help="cell name, axis letter or 'all'")
    gr.add_argument("--trial", type=int, default=0)
    gr.add_argument("-o", "--out", type=Path, required=True, help="folder for registration.png and .json")
    gr.add_argument("--detector", default="geometric",
                    help="geometric, oracle-seg, grounding-dino:DIR or owlv2:DIR (default: geometric)")
    b = sub.add_parser("speed", help="control steps per second of the episode client, renders included")
    b.add_argument("--cell", default="A1")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--replan-steps", type=int, default=5)
    return p


def _speed(args) -> None:
    """Episodes through the proxy to the reference policy server until `--steps` control steps;
    prints wall-clock steps per second and steps per CPU-second of this (the client) process."""

    from proxy.procs import start_proxy, start_reference_upstream

    from .cells import get_cell
    from .env import TabletopEnv
    from .episode import EpisodeConfig, run_episode

    cell = get_cell(args.cell)
    env = TabletopEnv(cell.task.layout)
    with start_reference_upstream() as upstream, start_proxy([upstream.url]) as proxy:
        config = EpisodeConfig(server=proxy.url, replan_steps=args.replan_steps, grounding=True,
                               max_steps=min(args.steps, 520))
        steps, trial, records = 0, 0, []
        wall, cpu = time.perf_counter(), time.process_time()
        while steps < args.steps:
            records.append(run_episode(config, cell, trial % 50, env))
            steps += records[-1]["steps"]
            trial += 1
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    sim = sum(r["sim_ms_per_step"] * r["steps"] for r in records) / steps
    print(
        f"{steps} control steps of cell {cell.name} in {len(records)} episodes, an observation every "
        f"{args.replan_steps} steps (two 224x224 renders and the oracle side channel each)"
    )
    print(f"  wall clock: {steps / wall:.0f} steps/s;  client CPU: {steps / cpu:.0f} steps per CPU-second (one core)")
    print(f"  physics and predicate alone: {sim:.2f} ms/step")


def _tasks(spec: str):
    from .tasks import TRAIN, get_task

    return list(TRAIN.values()) if spec == "train" else [get_task(t.strip()) for t in spec.split(",")]


def _record(args) -> None:
    from .progress import bar
    from .record import demonstrations, write

    tasks = _tasks(args.tasks)
    if args.demos < 1:
        raise ValueError("--demos must be at least 1")
    counts = {"kept": 0, "failed": 0}
    with bar(len(tasks) * args.demos, "recording") as shown:

        def seen(demo, failed):
            counts["failed" if failed else "kept"] += 1
            if not failed:
                shown.update()

        demos = list(demonstrations(tasks, args.demos, args.images, args.keep_failures, seen))
    write(args.out, demos)
    print(
        f"wrote {len(demos)} demonstrations of {len(tasks)} tasks to {args.out} "
        f"({counts['failed']} failed and were dropped)"
    )


def _checkpoint(args) -> None:
    if args.checkpoint is None and args.backbone != "habitual":
        raise ValueError(f"--checkpoint is needed for the {args.backbone} backbone (make one with train-backbone)")


def _grounding(args) -> None:
    """One picture per cell (``--cell`` takes a name, an axis letter or ``all``); with more than
    one cell, ``summary.json`` in OUT holds the instructed referents' errors pooled."""
    import numpy as np

    from .cells import select
    from .perception import picture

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


def _compare(args) -> None:
    from .benchmark.compare import compare, markdown

    text = markdown(compare(args.a, args.b))
    print(text, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


def _registration(args) -> None:
    from .benchmark.registration import measure

    if args.trials < 1:
        raise ValueError("--trials must be at least 1")
    result = measure(args.stats, args.detector, args.cells, args.trials, args.out)
    print(f"report: {args.out / 'report.md'}; all: {result['summary']['all']}")


def _fit_detector(args) -> None:
    import json

    from proxy.derive.profile import load_profile

    from .appearance import fit_detector

    if args.per_task < 1 or args.frames < 1 or args.epochs < 1:
        raise ValueError("--per-task, --frames and --epochs must be at least 1")
    summary = fit_detector(args.demos, args.out, load_profile(args.client), args.per_task, args.frames, args.epochs)
    print(json.dumps(summary, indent=1))


def _bench(args) -> None:
    from .benchmark import report
    from .benchmark.run import BenchConfig, run

    _checkpoint(args)
    cfg = BenchConfig(
        checkpoint=args.checkpoint, stats=args.stats, cells=args.cells, trials=args.trials,
        methods=tuple(args.methods.split(",")), chunk=args.chunk, replan_steps=args.replan_steps,
        workers=args.workers, out=args.out, max_steps=args.max_steps, backbone=args.backbone, ray=args.ray,
        serve_host=args.serve_host, resume=args.resume, cells_file=args.cells_file,
        tolerance_floor=args.tolerance_floor, refine=not args.no_refine, detector=args.detector,
    )
    print(f"report: {report.write(run(cfg), args.out)}")


def _train_visuomotor(args) -> None:
    """The visuomotor network on the same training demonstrations as `record` (same seeds),
    rendered once into OUT/dataset.npz; a checkpoint after every epoch (``--resume``)."""
    from .backbones.visuomotor import data
    from .backbones.visuomotor.train import Trainer, with_device
    from .record import Perturbation

    tasks = _tasks(args.tasks)
    perturbed = args.demos if args.perturbed_demos is None else args.perturbed_demos
    if (args.demos < 1 or perturbed < 0 or args.image_size < 32 or args.horizon < 1 or args.perturbed_spread <= 0
            or args.perturbed_scale < 0 or args.shift < 0 or args.referent_weight < 0):
        raise ValueError("--demos must be at least 1, --perturbed-demos at least 0, --image-size at least 32, "
                         "--horizon at least 1, --perturbed-spread above 0, --perturbed-scale, --shift and "
                         "--referent-weight at least 0")
    perturb = Perturbation(scale=args.perturbed_scale, spread=args.perturbed_spread)
    recipe = from_args(TrainConfig, args, epochs=TrainConfig().epochs if args.epochs is None else args.epochs)
    cfg = with_device(recipe, recipe.device)
    frames = data.cached(
        args.out / data.CACHE,
        data.manifest(tasks, args.demos, args.image_size, args.horizon, 0.1, perturbed, perturb),
        lambda: data.build(tasks, args.demos, args.image_size, args.horizon, 0.1, args.workers, perturbed, perturb),
    )
    print(
        f"training on {int((~frames.val).sum())} frames, validating on {int(frames.val.sum())} "
        f"({len(set(frames.demo[frames.val]))} held-out demonstrations), {cfg.epochs} epochs on {cfg.device}",
        file=sys.stderr,
        flush=True,
    )
    start = time.perf_counter()
    history = Trainer(frames, args.out, cfg, resume=args.resume, init=args.init).run()
    last = history[-1] if history else {}
    print(
        f"visuomotor backbone -> {args.out} ({time.perf_counter() - start:.0f} s this run; "
        f"last train loss {last.get('train_loss', float('nan')):.4f}, "
        f"validation L1 {last.get('val_loss') or float('nan'):.4f}; "
        f"loss curve {args.out / 'loss.png'})"
    )


def _train_backbone(args) -> None:
    """The same training demonstrations as `record` (same seeds), rendered, into a VINN index,
    a BC network or the visuomotor network."""
    from .backbones.vinn import VinnIndex, demo_frames
    from .progress import bar
    from .record import demonstrations

    if args.backbone == "visuomotor":
        _train_visuomotor(args)
        return
    tasks = _tasks(args.tasks)
    kept = [0]
    with bar(len(tasks) * args.demos, "demonstrating") as shown:

        def seen(demo, failed):
            if not failed:
                kept[0] += 1
                shown.update()

        demos = demonstrations(tasks, args.demos, images=True, on_demo=seen)
        index = VinnIndex.from_frames(demo_frames(demos), args.horizon, prompts=[t.instruction for t in tasks])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.backbone == "bc":
        from .backbones.bc import BcModel

        print(f"training the BC network on {len(index.features)} frames", file=sys.stderr, flush=True)
        BcModel.train(
            index.features, index.chunks, index.featurizer, epochs=60 if args.epochs is None else args.epochs
        ).save(args.out)
        print(f"BC network from {kept[0]} demonstrations -> {args.out}")
        return
    index.save(args.out)
    print(f"VINN index of {len(index.features)} frames from {kept[0]} demonstrations -> {args.out}")


def _serve_backbone(args) -> None:
    from openpi_server import WebsocketPolicyServer

    _checkpoint(args)
    if args.backbone == "habitual":
        from .backbones.habitual import HabitualPolicy

        policy = HabitualPolicy(args.chunk)
    elif args.backbone == "bc":
        from .backbones.bc import BcModel, BcPolicy

        policy = BcPolicy(BcModel.load(args.checkpoint), args.chunk)
    elif args.backbone == "visuomotor":
        import torch

        from .backbones.visuomotor.model import load
        from .backbones.visuomotor.policy import VisuomotorPolicy

        torch.set_num_threads(args.threads)
        policy = VisuomotorPolicy(load(args.checkpoint, args.device), args.chunk, args.device)
    else:
        from .backbones.vinn import VinnIndex, VinnPolicy

        policy = VinnPolicy(VinnIndex.load(args.checkpoint), args.chunk, args.k)
    print(f"serving {args.backbone} (chunk {args.chunk}) on {args.host}:{args.port}", file=sys.stderr, flush=True)
    WebsocketPolicyServer(policy, host=args.host, port=args.port).serve_forever()


def _backbone_speed(args) -> None:
    """Inference per chunk of the visuomotor backbone on one core, over rendered observations
    of a cell's stored initial states; checkpoint size; training time from its history."""
    import numpy as np
    import torch

    from .backbones.visuomotor.model import WEIGHTS, load
    from .backbones.visuomotor.policy import VisuomotorPolicy
    from .cells import get_cell, initial_state
    from .env import TabletopEnv
    from .episode import observation

    torch.set_num_threads(1)
    net = load(args.checkpoint)
    policy = VisuomotorPolicy(net, net.config.horizon)
    cell = get_cell(args.cell)
    env = TabletopEnv(cell.task.layout)
    observations = []
    for trial in range(10):
        env.reset(initial_state(cell, trial))
        observations.append(observation(env, cell, "speed", 0, grounding=False))
    for obs in observations:  # warm-up
        policy.infer(obs)
    times = []
    for k in range(args.queries):
        t = time.perf_counter()
        policy.infer(observations[k % len(observations)])
        times.append((time.perf_counter() - t) * 1e3)
    history_path = args.checkpoint / "history.json"
    history = json.loads(history_path.read_text()) if history_path.exists() else []
    params = sum(p.numel() for p in net.parameters())
    print(
        f"inference per chunk of {net.config.horizon} on one core: median {np.median(times):.2f} ms, "
        f"p99 {np.percentile(times, 99):.2f} ms ({args.queries} queries, {net.config.image_size} px)"
    )
    print(
        f"checkpoint: {(args.checkpoint / WEIGHTS).stat().st_size / 1e6:.1f} MB of weights, "
        f"{params / 1e6:.2f} M parameters"
    )
    if history:
        print(
            f"training: {len(history)} epochs in {sum(h['seconds'] for h in history) / 60:.1f} min "
            f"({np.median([h['samples_per_s'] for h in history]):.0f} samples/s median), last validation L1 "
            f"{history[-1]['val_loss']}"
        )


def _backbone_probe(args) -> None:
    """`backbones.probe` on each cell: a table of the follow and residual slopes."""
    from dataclasses import replace

    import torch

    from .backbones.probe import HEADER, Reference, probe
    from .backbones.visuomotor.model import load
    from .backbones.visuomotor.policy import VisuomotorPolicy
    from .cells import select
    from .env import TabletopEnv

    if args.trials < 1 or args.steps < 1 or args.shift <= 0:
        raise ValueError("--trials and --steps must be at least 1 and --shift above 0")
    torch.set_num_threads(1)
    policy = VisuomotorPolicy(load(args.checkpoint), 10)
    print("follow: 1 goes where the object is, 0 where it habitually was; residual: 0 corrects an offset "
          f"approach, 1 ignores it ({args.trials} states, +-{args.shift * 100:.0f} cm, {args.steps} steps)")
    print(HEADER)
    for cell in select(args.cells):
        env = TabletopEnv(cell.task.layout)
        print(probe(policy, cell, args.trials, args.shift, args.steps, env=env).row(), flush=True)
        if args.reference:
            row = probe(Reference(env, cell), cell, args.trials, args.shift, args.steps, env=env)
            print(replace(row, cell=f"{cell.name} demonstrator").row(), flush=True)


def _cells(args) -> None:
    from .cells import CELLS, write_states

    if args.file is not None:
        from . import cell_files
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


def _run(args) -> None:
    from .cell_files import load
    from .cells import select
    from .env import TabletopEnv
    from .episode import EpisodeConfig, grounding_source, run_episode

    cells = select(args.cell, load(args.cells_file) if args.cells_file else None)
    grounding = False if args.no_grounding else True if args.grounding == "oracle" else args.grounding
    grounding_source(grounding)   # a bad --grounding is refused before the first episode
    config = EpisodeConfig(server=args.server, replan_steps=args.replan_steps, grounding=grounding,
                           max_steps=args.max_steps, api_key=args.api_key,
                           refine=not args.no_refine)
    out = open(args.out, "w") if args.out else sys.stdout
    try:
        for cell in cells:
            env = TabletopEnv(cell.task.layout)
            wins = 0
            for trial in range(args.first_trial, args.first_trial + args.trials):
                record = run_episode(config, cell, trial, env)
                wins += record["success"]
                out.write(json.dumps(record) + "\n")
                out.flush()
            print(f"{cell.name}: {wins}/{args.trials} successes", file=sys.stderr)
    finally:
        if args.out:
            out.close()


def main(argv: list[str] | None = None) -> int:
    from .link import EpisodeError

    args = _parser().parse_args(argv)
    try:
        {
            "record": _record,
            "cells": _cells,
            "run": _run,
            "speed": _speed,
            "train-backbone": _train_backbone,
            "serve-backbone": _serve_backbone,
            "backbone-speed": _backbone_speed,
            "backbone-probe": _backbone_probe,
            "bench": _bench,
            "compare": _compare,
            "grounding": _grounding,
            "fit-detector": _fit_detector,
            "registration": _registration,
        }[args.command](args)
    except (KeyError, ValueError, IndexError, FileNotFoundError, EpisodeError, RuntimeError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"reguide-sim: error: {message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
