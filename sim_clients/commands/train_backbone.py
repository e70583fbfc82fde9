"""``reguide-sim train-backbone``: build a stand-in backbone from the training demonstrations."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from proxy.options import add_arguments, from_args

from ..backbones.visuomotor.recipe import TrainConfig
from ..errors import UsageError
from . import TRAINED, tasks_of


def add(sub) -> None:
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


def run(args) -> None:
    """The same training demonstrations as `record` (same seeds), rendered, into a VINN index,
    a BC network or the visuomotor network."""
    from ..backbones.vinn import VinnIndex, demo_frames
    from ..progress import bar
    from ..record import demonstrations

    if args.backbone == "visuomotor":
        _visuomotor(args)
        return
    tasks = tasks_of(args.tasks)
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
        from ..backbones.bc import BcModel

        print(f"training the BC network on {len(index.features)} frames", file=sys.stderr, flush=True)
        BcModel.train(
            index.features, index.chunks, index.featurizer, epochs=60 if args.epochs is None else args.epochs
        ).save(args.out)
        print(f"BC network from {kept[0]} demonstrations -> {args.out}")
        return
    index.save(args.out)
    print(f"VINN index of {len(index.features)} frames from {kept[0]} demonstrations -> {args.out}")


def _visuomotor(args) -> None:
    """The visuomotor network on the same training demonstrations as `record` (same seeds),
    rendered once into OUT/dataset.npz; a checkpoint after every epoch (``--resume``)."""
    from ..backbones.visuomotor import data
    from ..backbones.visuomotor.train import Trainer, with_device
    from ..record import Perturbation

    tasks = tasks_of(args.tasks)
    perturbed = args.demos if args.perturbed_demos is None else args.perturbed_demos
    if (args.demos < 1 or perturbed < 0 or args.image_size < 32 or args.horizon < 1 or args.perturbed_spread <= 0
            or args.perturbed_scale < 0 or args.shift < 0 or args.referent_weight < 0):
        raise UsageError("--demos must be at least 1, --perturbed-demos at least 0, --image-size at least 32, "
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
