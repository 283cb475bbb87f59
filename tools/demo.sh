#!/usr/bin/env bash
# The main job on the shipped dataset: calibrate the ceiling of datasets/demo, validate the map on
# the independent set datasets/demo-validation, compare with the truth, print the headline figures.
# Usage: tools/demo.sh [OUT]   (default out/demo). Called by `make demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/demo}
HB=.venv/bin/hiball
mkdir -p "$OUT"
echo "== 1/3 calibrate the LED ceiling (bundle adjustment, Dog-Leg, free poses) =="
$HB calibrate datasets/demo -o "$OUT/calibration" --overwrite
echo
echo "== 2/3 validate the calibrated map on an independent validation set =="
$HB validate datasets/demo-validation --ceiling "$OUT/calibration/ceiling.csv" -o "$OUT/validation" --overwrite
echo
echo "== 3/3 compare the calibrated map with the simulated truth =="
$HB compare "$OUT/calibration/ceiling.csv" datasets/demo/truth/truth_ceiling.csv -o "$OUT/compare" --overwrite
echo
echo "Outputs in $OUT: calibration/ (ceiling.csv, report.json, plots, calibration.rrd, ceiling.ply),"
echo "validation/, compare/. Open a recording with: .venv/bin/rerun $OUT/calibration/calibration.rrd"
