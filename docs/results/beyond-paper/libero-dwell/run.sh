#!/bin/bash
# X3 and X4 in LIBERO: the scripted check's false-transport cells (B4, O5; instructed half) and its
# habitual cells where S5 fires (A1, A2, A4), through a paper-exact proxy and proxies with --beyond X3
# and --beyond X4, on the same stored states, with the scripted check's statistics. After
# `make env env-libero`; about 8 minutes here. Its argument: the output folder.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=${1:-out/libero-dwell}
S=docs/results/libero-scripted-check/stats.json
mkdir -p $O
.venv/bin/python -m sim_clients.libero.scripted --port 18400 --chunk 5 > $O/scripted.log 2>&1 &
PIDS=$!
for m in paper:18401:none x3:18402:X3 x4:18403:X4; do
  IFS=: read -r n p x <<< "$m"
  .venv/bin/python -m proxy.cli serve --port $p --upstream ws://127.0.0.1:18400 --stats $S --replan-steps 5 \
    --beyond $x > $O/proxy-$n.log 2>&1 &
  PIDS="$PIDS $!"
done
trap 'kill $PIDS' EXIT
sleep 10
for m in paper:18401 x3:18402 x4:18403; do
  IFS=: read -r n p <<< "$m"
  .venv-libero/bin/reguide-libero run --server ws://127.0.0.1:$p --cells B4,O5 --trials 2 --max-steps 400 \
    --diagnostic instructed --out $O/instructed-$n > $O/instructed-$n.log 2>&1
  .venv-libero/bin/reguide-libero run --server ws://127.0.0.1:$p --cells A1,A2,A4 --trials 2 --max-steps 300 \
    --diagnostic habitual --out $O/habitual-$n > $O/habitual-$n.log 2>&1
done
