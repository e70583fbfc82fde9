#!/bin/bash
# The scripted check: statistics from the scripted policy's own LIBERO-layout demonstrations (8 of each
# of LIBERO's 9 anchor tasks that it completes, O1-O9), then the policy sent to the instructed referents
# and to the habitual ones (the anchor task's), through the proxy (the instructed one also without it).
# About 45 minutes here; it resumes where it stopped. Its argument: the output folder.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=${1:-out/libero/scripted-check}
mkdir -p $O/demos
for c in O1 O2 O3 O4 O5 O6 O7 O8 O9; do
  [ -s $O/demos/$c.hdf5 ] || .venv-libero/bin/reguide-libero record --cell $c --demos 8 --out $O/demos/$c.hdf5 >> $O/record.log 2>&1
done
[ -s $O/stats.json ] || .venv-libero/bin/reguide-stats mine $O/demos/*.hdf5 -o $O/stats.json >> $O/record.log 2>&1
.venv/bin/python -m sim_clients.libero.scripted --port 18300 --chunk 5 > $O/scripted.log 2>&1 &
SP=$!
.venv/bin/python -m proxy.cli serve --port 18301 --upstream ws://127.0.0.1:18300 --stats $O/stats.json --replan-steps 5 --beyond none > $O/proxy.log 2>&1 &
PX=$!
trap 'kill $SP $PX' EXIT
sleep 10
# bare (straight to the policy) and ReGuide (through the proxy), on the same stored states
.venv-libero/bin/reguide-libero bench --server ws://127.0.0.1:18301 --bare-server ws://127.0.0.1:18300 \
  --cells O2,O4,O5,A,B,C,D --trials 2 --max-steps 400 --diagnostic instructed --out $O/instructed > $O/instructed.log 2>&1
.venv-libero/bin/reguide-libero run --server ws://127.0.0.1:18301 --cells A,B,C --trials 2 --max-steps 300 \
  --diagnostic habitual --out $O/habitual > $O/habitual.log 2>&1
touch $O/done
