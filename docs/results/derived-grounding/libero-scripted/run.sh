#!/bin/bash
# The scripted check in LIBERO with the side channel derived at the proxy: the LIBERO client sends only
# openpi's keys (plus the scripted policy's own diagnostic/libero, which the proxy relays and never reads)
# to a proxy with --client libero-openpi (LIBERO-10's living-room scenes: libero-openpi-living; LIBERO-Object's
# floor scenes: libero-openpi-object), beside the
# same episodes sending the oracle side channel to a plain ReGuide proxy. The statistics and the preset's
# segmenter come from the scripted policy's own demonstrations (8 of each of O1-O9). Resumable; its
# argument is the output folder. After `make env env-libero`; about an hour here.
set -e
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"   # the repository
O=${1:-out/libero/derived-check}
SEG=${SEG:-}   # a segmenter folder to use instead of the preset's own (--detector fitted:DIR)
mkdir -p $O/demos $O/frames
for c in O1 O2 O3 O4 O5 O6 O7 O8 O9; do
  [ -s $O/demos/$c.hdf5 ] || .venv-libero/bin/reguide-libero record --cell $c --demos 8 --out $O/demos/$c.hdf5 >> $O/record.log 2>&1
done
[ -s $O/stats.json ] || .venv-libero/bin/reguide-stats mine $O/demos/*.hdf5 -o $O/stats.json >> $O/record.log 2>&1
DETECTOR=()
if [ -n "$SEG" ]; then DETECTOR=(--detector fitted:$SEG); fi
# the scripted policy served by openpi's server, and `serve PORT OPTIONS...`: a ReGuide proxy in front of it
.venv/bin/python -m sim_clients.libero.scripted --port 18300 --chunk 5 > $O/scripted.log 2>&1 &
PIDS=($!)
trap 'kill ${PIDS[@]}' EXIT
serve() {  # port, then the proxy's own options
  local port=$1; shift
  .venv/bin/python -m proxy.cli serve --port $port --upstream ws://127.0.0.1:18300 --stats $O/stats.json \
    --replan-steps 5 --beyond none "$@" > $O/proxy-$port.log 2>&1 &
  PIDS+=($!)
}
serve 18301 --trace-dir $O/traces/oracle
serve 18302 --client libero-openpi "${DETECTOR[@]}" --trace-dir $O/traces/derived
serve 18303 --client libero-openpi-object "${DETECTOR[@]}" --trace-dir $O/traces/derived-floor
serve 18304 --client libero-openpi-living "${DETECTOR[@]}" --trace-dir $O/traces/derived-living
sleep 15
bench() {  # folder, derived proxy's port, then reguide-libero's options
  local out=$1 port=$2; shift 2
  .venv-libero/bin/reguide-libero bench --server ws://127.0.0.1:18301 --zero-server ws://127.0.0.1:$port \
    --trials 2 --out $O/$out "$@" > $O/$out.log 2>&1
}
bench instructed 18302 --cells O2,O4,A,B3,B4,C2,C4,D1,D3,D4 --max-steps 400 --diagnostic instructed
bench instructed-living 18304 --cells O5,B1,B2,D2 --max-steps 400 --diagnostic instructed
bench instructed-floor 18303 --cells C1,C3 --max-steps 400 --diagnostic instructed
bench habitual 18302 --cells A,B3,B4,C2,C4 --max-steps 300 --diagnostic habitual
bench habitual-living 18304 --cells B1,B2 --max-steps 300 --diagnostic habitual
bench habitual-floor 18303 --cells C1,C3 --max-steps 300 --diagnostic habitual
.venv/bin/python -m sim_clients.libero.derived_report $O > $O/report.md
touch $O/done
