"""``reguide-stats``: mine demonstrations into a statistics file, show it, plot it.

    reguide-stats mine DEMOS... -o stats.json [--target Q --upper Q --lower Q --trigger Q ...]
    reguide-stats show stats.json
    reguide-stats plot stats.json -o DIR
    reguide-stats bench [--demos 500 --frames 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from .constants import MiningConfig
from .errors import StatsError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reguide-stats", description="ReGuide's demonstration statistics")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("mine", help="mine demonstration files (.hdf5, .csv) into one statistics file")
    m.add_argument("demos", nargs="+", type=Path)
    m.add_argument("-o", "--out", type=Path, required=True)
    for f in dataclasses.fields(MiningConfig):
        if f.type in ("float", "int", "str"):
            kind = {"float": float, "int": int, "str": str}[f.type]
            m.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default)
    s = sub.add_parser("show", help="print a statistics file as tables")
    s.add_argument("stats", type=Path)
    g = sub.add_parser("plot", help="PNG figures of a statistics file")
    g.add_argument("stats", type=Path)
    g.add_argument("-o", "--out", type=Path, required=True)
    b = sub.add_parser("bench", help="time the mining of synthetic demonstrations")
    b.add_argument("--demos", type=int, default=500)
    b.add_argument("--frames", type=int, default=300)
    return p


def _mine(args) -> None:
    from .mine import mine
    from .readers import read
    from .schema import validate

    config = MiningConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(MiningConfig)
                             if hasattr(args, f.name)})
    demos = []
    for path in args.demos:
        demos += read(path)
        print(f"read {path}: {len(demos)} demonstrations so far", file=sys.stderr)
    start = time.perf_counter()
    stats = mine(demos, config)
    validate(stats, str(args.out))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stats, indent=1) + "\n")
    print(f"mined {len(demos)} demonstrations ({stats['clauses_mined']} complete grasp-and-carry clauses) in "
          f"{time.perf_counter() - start:.1f} s -> {args.out}")


def _fmt(v, scale=1.0, nd=1) -> str:
    return "-" if v is None else f"{v * scale:.{nd}f}"


def _show(args) -> None:
    from .schema import load

    st = load(args.stats)
    g, c = st.globals, st.config
    print(f"{args.stats}: {st.demos} demonstrations from {', '.join(st.sources)}")
    print(f"levels: target Q{c.target}, upper Q{c.upper}, lower Q{c.lower}, trigger Q{c.trigger}; "
          f"n={c.n_consecutive}, epsilon={c.epsilon * 1000:.0f} mm, bins {c.bin_width * 100:.0f} cm")
    print(f"tracking gains kappa_p={g.kappa_p:.3f} kappa_R={g.kappa_R:.3f}; step bounds "
          f"s={_fmt(g.step_approach, 100, 2)} cm (approach), {_fmt(g.step_carry, 100, 2)} cm (carry), "
          f"s_R={g.step_rot:.3f} rad; failure to bind N={g.N} ({g.N_after_clause} after a clause)")
    print(f"action envelope (G12, Q{c.envelope} of the commands): translation {g.envelope_approach:.2f} "
          f"(approach), {g.envelope_carry:.2f} (carry), rotation {g.envelope_rot:.2f}")
    print("\nobject type        demos  rho[cm]  entry z[cm]  align z[cm]  grip band[cm]  symmetric")
    for name, t in st.types.items():
        print(
            f"{name:<18}{t.demos:>6}{_fmt(t.commitment_radius, 100):>9}{_fmt(t.entry_altitude, 100):>13}"
            f"{_fmt(t.alignment_altitude, 100):>13}{_fmt(t.gripper_band, 100, 2):>15}  {t.symmetric}"
        )
    print(
        "\ndestination class  demos  carry r[cm]  release offset [cm]     tol[cm]  dwell  release  masked  profile bins"
    )
    for name, k in st.classes.items():
        off = "(" + ", ".join(_fmt(v, 100) for v in k.release_offset) + ")"
        bins = len(k.profile.distance) if k.profile else 0
        print(
            f"{name:<18}{k.demos:>6}{_fmt(k.carry_radius, 100):>13}  {off:<22}{_fmt(k.release_tolerance, 100):>8}"
            f"{_fmt(k.dwell_steps, 1, 0):>7}{_fmt(k.release_steps, 1, 0):>9}  {str(k.masked):<7}{bins:>6}"
        )
    print("\ngrasp slices (object type x task)           demos  offset [cm]            tau_R[rad]  yaw tol  r_e[cm]")
    for s in (s for s in st.slices if s.level == "task"):
        off = "(" + ", ".join(_fmt(v, 100) for v in s.grasp_offset) + ")"
        print(
            f"{s.type + ' x ' + s.task:<44}{s.demos:>6}  {off:<22}{_fmt(s.posture_tolerance, 1, 3):>10}"
            f"{_fmt(s.yaw_tolerance, 1, 3):>9}{_fmt(s.lateral_tolerance, 100, 2):>9}"
        )
    p = st.push
    if p is None:
        print("\npushes: none demonstrated")
    else:
        print(f"\npushes ({p.demos}, U1/U2): pre-contact {_fmt(p.gap, 100)} cm behind the rear face, "
              f"{_fmt(p.lateral, 100)} cm lateral, {_fmt(p.height, 100)} cm over the bottom, tolerance "
              f"{_fmt(p.tolerance, 100)} cm, yaw {p.yaw:.3f} rad (tau_R {p.posture:.3f}), "
              f"hover {_fmt(p.hover, 100)} cm; "
              f"band {_fmt(p.band, 100)} cm, step {_fmt(p.step, 100)} cm; travel Q.05/.5/.95 "
              + "/".join(_fmt(v, 100) for v in p.displacement) + " cm, stop from the destination's centre "
              + "/".join(_fmt(v, 100) for v in p.end_offset) + " cm")
    scenes = (f"{k} ({len(v.tasks)} tasks, embedding of {v.embedding_frames} frames)" for k, v in st.scenes.items())
    print("\nscenes: " + "; ".join(scenes))


def _plot(args) -> None:
    from .plots import plot_all
    from .schema import load

    for path in plot_all(load(args.stats), args.out):
        print(path)


def _bench(args) -> None:
    from .mine import mine
    from .synthetic import make_demos

    demos = make_demos(args.demos, frames=args.frames)
    start = time.perf_counter()
    cpu = time.process_time()
    mine(demos)
    print(
        f"mined {args.demos} demonstrations of {args.frames} frames in {time.perf_counter() - start:.2f} s "
        f"({time.process_time() - cpu:.2f} s of CPU, one core)"
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        {"mine": _mine, "show": _show, "plot": _plot, "bench": _bench}[args.command](args)
    except (StatsError, OSError) as exc:   # a bug (any other exception) is a traceback
        print(f"reguide-stats: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
