"""``reguide-sim bench``: the paired compositional benchmark: backbone, proxy, episodes, report."""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError
from . import BACKBONES, need_checkpoint


def add(sub) -> None:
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
    m.add_argument("--traces", action="store_true",
                   help="the guided methods' proxies write one JSON-lines trace of decisions per session (an episode) "
                        "to OUT/traces/METHOD/ (reguide-proxy serve --trace-dir)")
    m.add_argument("--videos", type=int, default=0, metavar="K",
                   help="rollout videos of the first K trials of each cell and method, both cameras and the proxy's "
                        "mode and cause as a caption (OUT/videos/*.mp4; needs imageio-ffmpeg, the video extra)")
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


def run(args) -> None:
    from ..benchmark import report
    from ..benchmark.run import BenchConfig, run

    need_checkpoint(args)
    if args.trials < 1 or args.workers < 1 or args.videos < 0:
        raise UsageError("--trials and --workers must be at least 1, --videos at least 0")
    cfg = BenchConfig(
        checkpoint=args.checkpoint, stats=args.stats, cells=args.cells, trials=args.trials,
        methods=tuple(args.methods.split(",")), chunk=args.chunk, replan_steps=args.replan_steps,
        workers=args.workers, out=args.out, max_steps=args.max_steps, backbone=args.backbone, ray=args.ray,
        serve_host=args.serve_host, resume=args.resume, cells_file=args.cells_file,
        tolerance_floor=args.tolerance_floor, refine=not args.no_refine, detector=args.detector,
        videos=args.videos, traces=args.traces,
    )
    print(f"report: {report.write(run(cfg), args.out)}")
