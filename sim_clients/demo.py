"""``make demo``: the closed loop on an embedded default.

By default it runs the shipped learned network, v10 (``docs/results/visuomotor-v10/checkpoint``),
with the statistics it was benchmarked with (``docs/results/visuomotor-v10/stats.json``, mined
from ``reguide-sim record --tasks train --demos 50``): a small paired benchmark, bare against
ReGuide (the paper's method, and the proxy's default, `METHODS`), over a few cells of every
axis, the backbone served by openpi's server and the proxy in front of it; then it prints the
table. Nothing is recorded or trained.

``python -m sim_clients.demo --backbone vinn`` is the older demo: it records a few training
demonstrations, mines their statistics and builds the VINN stand-in from them (cached in
``out/demo/``) before the same benchmark.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from proxy.guidance.beyond import DEFAULT

OUT = Path("out/demo")
SHIPPED = Path(__file__).resolve().parent.parent / "docs" / "results" / "visuomotor-v10"
CELLS = {"visuomotor": "O4,O7,A1,A3,B3,B4,C1,C4,D1,D3", "vinn": "O2,O7,A1,A3,B2,B3,C1,C2,D1,D3"}
"""Two cells of every axis; for v10, cells where guidance wins and cells where it does not."""
TRIALS = {"visuomotor": 4, "vinn": 3}
METHODS = ("bare", "reguide", "reguide:" + "+".join(sorted(DEFAULT)))
"""The bare backbone, the paper's method and the proxy's default (`proxy.guidance.beyond.DEFAULT`)."""
DEMOS_PER_TASK = 10
DATA_VERSION = "5"
"""Bumped whenever the demonstrator, the scenes or the statistics file change, so that a stale
VINN cache is rebuilt."""


def _say(text: str) -> None:
    print(text, flush=True)


def _vinn_inputs() -> tuple[Path, Path]:
    """Record demonstrations, mine their statistics and build the VINN index (cached)."""
    from stats.mine import mine
    from stats.readers import read

    from .backbones.vinn import VinnIndex, demo_frames
    from .progress import bar
    from .record import demonstrations, write
    from .tasks import TRAIN

    demos_path, stats_path, vinn_path = OUT / "demos.hdf5", OUT / "stats.json", OUT / "vinn.npz"
    version = OUT / "version"
    if not version.exists() or version.read_text().strip() != DATA_VERSION:
        for stale in (demos_path, stats_path, vinn_path):
            stale.unlink(missing_ok=True)
        version.write_text(DATA_VERSION + "\n")
    if not (demos_path.exists() and vinn_path.exists()):
        _say(f"      recording {DEMOS_PER_TASK} scripted demonstrations of each of the {len(TRAIN)} training tasks")
        with bar(len(TRAIN) * DEMOS_PER_TASK, "      demonstrations") as shown:
            demos = list(demonstrations(list(TRAIN.values()), DEMOS_PER_TASK, images=True,
                                        on_demo=lambda demo, failed: failed or shown.update()))
        _say(f"      building the VINN backbone from their {sum(len(d.actions) for d in demos)} frames")
        VinnIndex.from_frames(demo_frames(demos), horizon=16).save(vinn_path)
        for d in demos:  # the statistics file needs no images
            d.obs.pop("agentview_rgb"), d.obs.pop("eye_in_hand_rgb")
        write(demos_path, demos)
    if not stats_path.exists():
        _say("      mining the demonstration statistics ReGuide reads")
        stats_path.write_text(json.dumps(mine(read(demos_path))))
    return vinn_path, stats_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_clients.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", choices=tuple(CELLS), default="visuomotor",
                        help="the shipped learned network v10 (default), or VINN built from fresh demonstrations")
    parser.add_argument("--trials", type=int, default=None, help="episodes a cell and method (default: 4, VINN 3)")
    args = parser.parse_args(argv)
    if args.trials is not None and args.trials < 1:
        parser.error(f"--trials {args.trials} must be at least 1")
    from .benchmark import report
    from .benchmark.run import BenchConfig, run

    OUT.mkdir(parents=True, exist_ok=True)
    start = time.time()
    cells, trials = CELLS[args.backbone], args.trials or TRIALS[args.backbone]
    if args.backbone == "visuomotor":
        checkpoint, stats = SHIPPED / "checkpoint", SHIPPED / "stats.json"
        _say(f"[1/3] the shipped network v10 ({checkpoint}) and its statistics ({stats})")
    else:
        _say("[1/3] VINN from fresh demonstrations (cached in out/demo/)")
        checkpoint, stats = _vinn_inputs()
    _say(f"[2/3] paired benchmark: cells {cells}, {trials} trials each, bare {args.backbone} against {args.backbone} "
         f"through ReGuide, the paper's method ({METHODS[1]}) and the proxy's default ({METHODS[2]}); the backbone "
         "served by openpi's server, the proxy in front of it")
    out = OUT / f"bench-{args.backbone}"
    results = run(BenchConfig(checkpoint=checkpoint, stats=stats, backbone=args.backbone, cells=cells, trials=trials,
                              methods=METHODS, workers=2, out=out))
    path = report.write(results, out)
    _say(f"[3/3] report: {path} (figures beside it); done in {time.time() - start:.0f} s\n")
    text = path.read_text()
    print("Success per axis " + text.split("## Successes per cell")[0].split("## Success per axis")[1].strip())
    print("\nThis is a small demo run; docs/results/visuomotor-v10 has the full benchmark (27 cells x 50) and "
          "docs/benchmark.md how to run it.", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
