"""``make demo``: the closed loop on an embedded default.

Records a small set of training demonstrations and mines their statistics (cached in
`out/demo/`), builds the VINN stand-in backbone from the same demonstrations, then runs a small
paired benchmark, bare against ReGuide, over a few cells of every axis, and prints the table.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

OUT = Path("out/demo")
DEMOS_PER_TASK = 10
CELLS = "O2,O7,A1,A3,B2,B3,C1,C2,D1,D3"
TRIALS = 3
DATA_VERSION = "5"
"""Bumped whenever the demonstrator, the scenes or the statistics file change, so that a stale
cache is rebuilt."""


def _say(text: str) -> None:
    print(text, flush=True)


def main() -> None:
    from stats.mine import mine
    from stats.readers import read

    from .backbones.vinn import VinnIndex, demo_frames
    from .benchmark import report
    from .benchmark.run import BenchConfig, run
    from .progress import bar
    from .record import demonstrations, write
    from .tasks import TRAIN

    OUT.mkdir(parents=True, exist_ok=True)
    start = time.time()
    demos_path, stats_path, vinn_path = OUT / "demos.hdf5", OUT / "stats.json", OUT / "vinn.npz"
    version = OUT / "version"
    if not version.exists() or version.read_text().strip() != DATA_VERSION:
        for stale in (demos_path, stats_path, vinn_path):
            stale.unlink(missing_ok=True)
        version.write_text(DATA_VERSION + "\n")
    if not (demos_path.exists() and vinn_path.exists()):
        _say(f"[1/4] recording {DEMOS_PER_TASK} scripted demonstrations of each of the {len(TRAIN)} training tasks "
             "(with camera images, for the backbone)")
        with bar(len(TRAIN) * DEMOS_PER_TASK, "      demonstrations") as shown:
            demos = list(demonstrations(list(TRAIN.values()), DEMOS_PER_TASK, images=True,
                                        on_demo=lambda demo, failed: failed or shown.update()))
        _say(f"      building the VINN backbone from their {sum(len(d.actions) for d in demos)} frames")
        VinnIndex.from_frames(demo_frames(demos), horizon=16).save(vinn_path)
        for d in demos:  # the statistics file needs no images
            d.obs.pop("agentview_rgb"), d.obs.pop("eye_in_hand_rgb")
        write(demos_path, demos)
    else:
        _say(f"[1/4] demonstrations and backbone cached in {OUT}")
    if not stats_path.exists():
        _say("[2/4] mining the demonstration statistics ReGuide reads")
        stats_path.write_text(json.dumps(mine(read(demos_path))))
    else:
        _say(f"[2/4] statistics cached in {stats_path}")
    _say(f"[3/4] paired benchmark: cells {CELLS}, {TRIALS} trials each, bare VINN against VINN through ReGuide "
         "(backbone served by openpi's server, the proxy in front of it)")
    results = run(BenchConfig(vinn_path, stats_path, cells=CELLS, trials=TRIALS, workers=2, out=OUT / "bench"))
    path = report.write(results, OUT / "bench")
    _say(f"[4/4] report: {path} (figures beside it); done in {time.time() - start:.0f} s\n")
    text = path.read_text()
    print("Success per axis " + text.split("## Successes per cell")[0].split("## Success per axis")[1].strip())
    print("\nThis is a small demo run; see docs/benchmark.md for the full benchmark.", file=sys.stderr)


if __name__ == "__main__":
    main()
