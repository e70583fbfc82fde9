#!/bin/bash
# openpi's LIBERO example client, unmodified (examples/libero/main.py of openpi), against the
# reference policy (openpi's server) directly and through our proxy; the replay videos compared.
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
# OPENPI: a checkout of openpi (its examples/libero/main.py, unmodified); .venv-libero also needs
# openpi's example dependencies: .venv-libero/bin/pip install tyro "imageio[ffmpeg]"
OPENPI=${OPENPI:?set OPENPI to a checkout of openpi}
O=out/libero/openpi-example
mkdir -p $O
.venv/bin/python -m proxy.reference_upstream --port 18000 --chunk 10 --dim 7 > $O/upstream.log 2>&1 &
UP=$!
.venv/bin/python -m proxy.cli serve --port 18001 --upstream ws://127.0.0.1:18000 > $O/proxy.log 2>&1 &
PX=$!
sleep 8
MUJOCO_GL=egl .venv-libero/bin/python "$OPENPI"/examples/libero/main.py --args.host 127.0.0.1 --args.port 18000 --args.task-suite-name libero_spatial --args.num-trials-per-task 1 --args.video-out-path $O/direct > $O/direct.log 2>&1
MUJOCO_GL=egl .venv-libero/bin/python "$OPENPI"/examples/libero/main.py --args.host 127.0.0.1 --args.port 18001 --args.task-suite-name libero_spatial --args.num-trials-per-task 1 --args.video-out-path $O/proxied > $O/proxied.log 2>&1
kill $UP $PX
(cd $O/direct && md5sum *.mp4) > $O/direct.md5
(cd $O/proxied && md5sum *.mp4) > $O/proxied.md5
diff $O/direct.md5 $O/proxied.md5 && echo "the same replay videos, byte for byte"
