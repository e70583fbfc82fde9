#!/bin/bash
# The scripted check: habitual (the anchor task's referents) and instructed, through the proxy
# with statistics mined from the expert's LIBERO-layout demonstrations.
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=out/libero/trigger
mkdir -p $O
if [ ! -f out/libero/stats.json ]; then   # the statistics: the expert's demonstrations of 6 anchor tasks
  for c in O2 O4 O6 O7 O8 O9; do
    .venv-libero/bin/reguide-libero record --cell $c --demos 8 --out out/libero/demos/$c.hdf5
  done
  .venv-libero/bin/reguide-stats mine out/libero/demos/*.hdf5 -o out/libero/stats.json
fi
.venv/bin/python -m sim_clients.libero.scripted --port 18100 --chunk 5 > $O/scripted.log 2>&1 &
SP=$!
.venv/bin/python -m proxy.cli serve --port 18101 --upstream ws://127.0.0.1:18100 --stats out/libero/stats.json --replan-steps 5 > $O/proxy.log 2>&1 &
PX=$!
sleep 10
for d in habitual instructed; do
  .venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18101 --cells A1,A2,A3,A4,B1,B2,B3,B4,C1,C2,C3,C4 --trials 2 --max-steps 300 --diagnostic $d --out $O/$d > $O/$d.log 2>&1
done
# the instructed policy bare (no proxy) on four cells, and through the proxy on its own tasks
.venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18100 --no-grounding --cells A2,A4,B3,B4 --trials 2 \
  --max-steps 300 --diagnostic instructed --out $O/bare-instructed > $O/bare.log 2>&1
.venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18101 --cells O2,O4 --trials 2 --max-steps 300 \
  --diagnostic instructed --out $O/orig-instructed > $O/orig.log 2>&1
kill $SP $PX
touch $O/done
