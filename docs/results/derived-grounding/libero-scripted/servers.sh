# Sourced by run.sh here and by ../libero-living/run.sh, with $O the output folder holding stats.json: the
# scripted policy served by openpi's server on port 18300, and `serve PORT OPTIONS...`, a ReGuide proxy in front
# of it with the check's statistics. Every process started is stopped when the script exits.
.venv/bin/python -m sim_clients.libero.scripted --port 18300 --chunk 5 > $O/scripted.log 2>&1 &
PIDS=($!)
trap 'kill ${PIDS[@]}' EXIT
serve() {  # port, then the proxy's own options
  local port=$1; shift
  .venv/bin/python -m proxy.cli serve --port $port --upstream ws://127.0.0.1:18300 --stats $O/stats.json \
    --replan-steps 5 --beyond none "$@" > $O/proxy-$port.log 2>&1 &
  PIDS+=($!)
}
