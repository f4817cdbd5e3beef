#!/usr/bin/env sh
# A minimal wosplan client in curl: the wire contract v1 over HTTP, nothing else.
#
#   sh examples/clients/move.sh [URL]            (default http://127.0.0.1:8080)
#   WOSPLAN_TOKEN=... sh examples/clients/move.sh
#
# Moves the FR3 of the default cell 5 cm along y and back (two waypoints of 0.6 s, absolute poses
# near its ready pose [0.307, 0, 0.487] with the tool pointing down), waits (advancing the clock of
# a lockstep daemon, `wosplan serve --clock lockstep`), and prints the motion's status.
set -eu
URL=${1:-${WOSPLAN_URL:-http://127.0.0.1:8080}}
AUTH=""
[ -n "${WOSPLAN_TOKEN:-}" ] && AUTH="Authorization: Bearer $WOSPLAN_TOKEN"

req() {  # req METHOD PATH [JSON]
  if [ $# -ge 3 ]; then
    curl -sS -X "$1" -H "Content-Type: application/json" ${AUTH:+-H "$AUTH"} -d "$3" "$URL$2"
  else
    curl -sS -X "$1" ${AUTH:+-H "$AUTH"} "$URL$2"
  fi
}

echo "health:  $(req GET /healthz)"
echo "robots:  $(req GET /v1/robots | head -c 200)..."
echo "state:   $(req GET /v1/robots/fr3/state | head -c 160)..."

ANSWER=$(req POST /v1/robots/fr3/rt-move-cartesian '{
  "waypoints": [
    {"pose": [0.307, 0.05, 0.487, 3.14159, 0.0, 0.0], "duration": 0.6},
    {"pose": [0.307, 0.00, 0.487, 3.14159, 0.0, 0.0], "duration": 0.6}
  ],
  "on_infeasible": "stretch"
}')
echo "move:    $(echo "$ANSWER" | head -c 200)..."
MOTION=$(echo "$ANSWER" | sed -n 's/.*"motion_id": *"\([^"]*\)".*/\1/p')
[ -n "$MOTION" ] || { echo "no motion_id in the answer" >&2; exit 1; }

# a lockstep daemon runs only when advanced; a real-time one answers 409 here, so just sleep
if req GET /v1/sim | grep -q '"lockstep"'; then
  echo "advance: $(req POST /v1/sim/advance '{"seconds": 1.4}')"
else
  sleep 1.4
fi
STATUS=$(req GET "/v1/robots/fr3/motions/$MOTION")
echo "motion:  $STATUS"
echo "$STATUS" | grep -q '"succeeded"'
