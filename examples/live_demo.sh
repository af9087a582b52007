#!/usr/bin/env bash
# Live references in the SIL demo: the controller starts at rest and follows what is
# streamed to it: a path (examples/live_path.csv), a re-plan sent 6 s later
# (a re-plan that switches mid-run), then a teleop stream from stdin that falls
# silent (the 0.5 s cmd timeout brings the reference to rest). Writes out/live-demo/.
# Extra arguments go to `ssmp sil` (on a loaded machine: --rt-priority 20).
set -euo pipefail
SSMP=${SSMP:-.venv/bin/ssmp}
PORT=${PORT:-47110}
OUT=${OUT:-out/live-demo}
cd "$(dirname "$0")/.."
"$SSMP" sil --reference "udp:$PORT" --duration 25 --out "$OUT" "$@" &
ctrl=$!
trap 'kill $ctrl 2>/dev/null || true' EXIT
sleep 3  # start-up (imports, drives enabling)
"$SSMP" send-path examples/live_path.csv --to "udp:$PORT"
sleep 6
"$SSMP" send-path examples/live_replan.csv --to "udp:$PORT"  # a re-plan from about here
sleep 5
printf '0.4 0.15 3\n0.3 -0.1 2\n' | "$SSMP" teleop --stdin --to "udp:$PORT"
wait $ctrl
trap - EXIT
