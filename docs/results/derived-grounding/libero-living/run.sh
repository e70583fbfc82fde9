#!/bin/bash
# The scripted check's LIBERO-10 living-room cells (B1, B2, D2) with the side channel derived through
# --client libero-openpi-living, beside the oracle side channel: the servers and options of
# ../libero-scripted/run.sh, with its stored statistics. After `make env env-libero`; about 10 minutes
# here. Its argument is the output folder.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=${1:-out/libero/living-check}
mkdir -p $O
cp docs/results/derived-grounding/libero-scripted/stats.json $O/stats.json
source docs/results/derived-grounding/libero-scripted/servers.sh
serve 18301 --trace-dir $O/traces/oracle
serve 18302 --client libero-openpi-living --trace-dir $O/traces/derived
sleep 15
bench() {  # folder, then reguide-libero's options
  local out=$1; shift
  .venv-libero/bin/reguide-libero bench --server ws://127.0.0.1:18301 --zero-server ws://127.0.0.1:18302 \
    --trials 2 --out $O/$out "$@" > $O/$out.log 2>&1
}
bench habitual --cells B1,B2 --max-steps 300 --diagnostic habitual
bench instructed --cells B1,B2,D2 --max-steps 400 --diagnostic instructed
.venv/bin/python -m sim_clients.libero.derived_report $O > $O/report.md
