#!/bin/bash
# The scripted check: statistics from the scripted policy's own LIBERO-layout demonstrations (8 of each
# of 6 anchor tasks), then the policy sent to the instructed referents and to the habitual ones
# (the anchor task's), through the proxy.
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=out/libero/scripted-check
for c in O1 O2 O3 O4 O6 O7 O8 O9; do
  .venv-libero/bin/reguide-libero record --cell $c --demos 8 --out $O/demos/$c.hdf5 >> $O/record.log 2>&1
done
.venv-libero/bin/reguide-stats mine $O/demos/*.hdf5 -o $O/stats.json >> $O/record.log 2>&1
.venv/bin/python -m sim_clients.libero.scripted --port 18300 --chunk 5 > $O/scripted.log 2>&1 &
SP=$!
.venv/bin/python -m proxy.cli serve --port 18301 --upstream ws://127.0.0.1:18300 --stats $O/stats.json --replan-steps 5 > $O/proxy.log 2>&1 &
PX=$!
sleep 10
.venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18301 --cells O2,O4,A2,A4,B3,B4 --trials 2 --max-steps 300 --diagnostic instructed --out $O/instructed > $O/instructed.log 2>&1
.venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18301 --cells A2,A4,B3,B4,C1,C3 --trials 2 --max-steps 300 --diagnostic habitual --out $O/habitual > $O/habitual.log 2>&1
kill $SP $PX
touch $O/done
