#!/bin/bash
# openpi's LIBERO example client, unmodified (examples/libero/main.py of openpi), through a proxy with
# --client libero-openpi in front of the reference policy (openpi's server; its chunk a deterministic
# function of the state and prompt, scaled by SCALE: at 0.25 it moves about as far per step as the
# demonstrations do, 1 cm, where at 1 it moves 4 cm a step, which the proxy's jump rule reads as
# resets); the side channel the proxy derived (its trace) held against the simulator's, episode by
# episode. Its argument: the output folder.
# OPENPI: a checkout of openpi; .venv-libero also needs openpi's example dependencies:
#   .venv-libero/bin/pip install tyro "imageio[ffmpeg]"
# STATS: the statistics the proxy runs with (default: those of the derived scripted check).
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
OPENPI=${OPENPI:?set OPENPI to a checkout of openpi}
O=${1:-out/libero/openpi-example-derived}
STATS=${STATS:-out/libero/derived-check/stats.json}
TRIALS=${TRIALS:-2}
SCALE=${SCALE:-0.25}
mkdir -p $O
.venv/bin/python -m proxy.reference_upstream --port 18010 --chunk 10 --dim 7 --scale $SCALE > $O/upstream.log 2>&1 &
UP=$!
.venv/bin/python -m proxy.cli serve --port 18011 --upstream ws://127.0.0.1:18010 --stats $STATS \
  --client libero-openpi --beyond none --trace-dir $O/trace > $O/proxy.log 2>&1 &
PX=$!
trap 'kill $UP $PX' EXIT
sleep 10
MUJOCO_GL=egl .venv-libero/bin/python "$OPENPI"/examples/libero/main.py --args.host 127.0.0.1 --args.port 18011 \
  --args.task-suite-name libero_spatial --args.num-trials-per-task $TRIALS --args.video-out-path $O/videos > $O/example.log 2>&1
.venv-libero/bin/python -m sim_clients.libero.openpi_example truth --suite libero_spatial --trials $TRIALS --out $O/truth.json
.venv/bin/python -m sim_clients.libero.openpi_example report --trace "$(ls $O/trace/*.jsonl | head -1)" --truth $O/truth.json > $O/report.md
cat $O/report.md
