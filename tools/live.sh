#!/usr/bin/env bash
# The live demo in one command (`make live`): a simulated rig tracked live on a map calibrated by
# hiball, both under the world of the shipped campaign datasets/demo.
#   1. the map: OUT/calibration of `make demo` when hiball wrote it from datasets/demo, else
#      `hiball calibrate datasets/demo -o out/live/calibration` (~15 s);
#   2. `hiball track --device sim --scene datasets/demo --ceiling MAP`: the simulated head,
#      ceiling and controller of that same world, on the simulated USB bus through pyusb; the
#      head held still 3 s (the tracker finds it from one sweep), then tracked live for
#      DURATION s; every pose as OSC on 127.0.0.1:9000, poses.csv and summary.json in
#      out/live/track, and at the end the error against the simulated truth.
# Usage: tools/live.sh [DURATION_S] [extra `hiball track` options, e.g. --spawn]
# (LIVE_OUT=DIR writes DIR/calibration and DIR/track instead of out/live/...)
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION=${1:-20}
shift || true
HB=.venv/bin/hiball
DEMO_CAL=${DEMO_OUT:-out/demo}/calibration
LIVE_OUT=${LIVE_OUT:-out/live}
CAL=$LIVE_OUT/calibration
if .venv/bin/python - "$DEMO_CAL" <<'PY'
import sys
from pathlib import Path
from hiball_graph.output import read_marker
d = Path(sys.argv[1])
m = read_marker(d) or {}
ok = (m.get("command") == "calibrate" and m.get("state") == "complete"
      and (d / "ceiling.csv").is_file()
      and any(Path(i).resolve() == Path("datasets/demo/measurements").resolve()
              for i in m.get("inputs", [])))
sys.exit(0 if ok else 1)
PY
then
  CAL=$DEMO_CAL
  echo "== 1/2 the map: $CAL/ceiling.csv (calibrated from datasets/demo by \`make demo\`) =="
else
  echo "== 1/2 calibrate the map of datasets/demo (bundle adjustment; ~15 s) =="
  $HB calibrate datasets/demo -o "$CAL" --overwrite -q | head -4
fi
echo
echo "== 2/2 track live for $DURATION s: simulated rig under datasets/demo's world, on that map =="
echo "   poses as OSC on 127.0.0.1:9000: watch them with  .venv/bin/python tools/pose_listener.py"
echo "   (another terminal); in the rerun viewer:  make live LIVE_ARGS=--spawn ; Ctrl-C stops"
$HB track --device sim --scene datasets/demo --ceiling "$CAL/ceiling.csv" --duration "$DURATION" \
  -o "$LIVE_OUT/track" --overwrite "$@"
echo
echo "Outputs: $LIVE_OUT/track/poses.csv (every pose, as streamed), $LIVE_OUT/track/summary.json"
echo "(latency, real-time factor, gaps, error against the simulated truth); the map: $CAL/."
