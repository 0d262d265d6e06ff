#!/usr/bin/env bash
# The whole OneBEV chain on the built-in synthetic data (run by `make demo`, after `make setup`):
# synthesise nuScenes and DeepAccident roots -> build both benchmarks -> stats and pictures ->
# a short training of the tiny model -> evaluation against the prior baseline -> a prediction picture.
set -euo pipefail
OUT=${1:-demo-out}
BIN=.venv/bin
rm -rf "$OUT"  # a fresh run every time: the demo writes everything it shows
mkdir -p "$OUT"
step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }

step "1/7 synthesise a nuScenes root and a DeepAccident root"
$BIN/onebev-synth nuscenes --out "$OUT/nuscenes-raw" --frames-per-scene 24 \
    --preview "$OUT/nuscenes-contact-sheet.png"
$BIN/onebev-synth deepaccident --out "$OUT/deepaccident-raw" --image-size 800x450 \
    --preview "$OUT/deepaccident-contact-sheet.png"

step "2/7 build nuScenes-360 and DeepAccident-360"
$BIN/onebev-build nuscenes --root "$OUT/nuscenes-raw" --version v1.0-mini --out "$OUT/nuscenes360" \
    --classes map+objects  # the 6 map classes, then vehicle and pedestrian from the annotated boxes
$BIN/onebev-build deepaccident --root "$OUT/deepaccident-raw" --out "$OUT/deepaccident360"

step "3/7 class statistics"
$BIN/onebev-stats "$OUT/nuscenes360" --plot "$OUT/nuscenes360-stats.png"
$BIN/onebev-stats "$OUT/deepaccident360"
$BIN/onebev-stats --raw deepaccident "$OUT/deepaccident-raw" --plot "$OUT/deepaccident-raw-tags.png"

step "4/7 preview of one frame"
$BIN/onebev-show "$OUT/nuscenes360" --split mini_val --index 0 --out "$OUT/nuscenes360-frame.png"

# mini_val is the split the demo reports, so nothing is selected on it: it is scored every 3 epochs for the
# learning curve only (--keep-best false: no best.pt), and the final weights, last.pt, are what is evaluated.
step "5/7 train the tiny model (CPU) on mini_train"
$BIN/onebev-train --data "$OUT/nuscenes360" --config tiny --out "$OUT/run" --keep-best false
cp "$OUT/run/learning.png" "$OUT/learning.png"

step "6/7 evaluate last.pt on mini_val against the prior baseline"
$BIN/onebev-eval --data "$OUT/nuscenes360" --checkpoint "$OUT/run/last.pt" --split mini_val --baseline \
    --json "$OUT/eval.json"

step "7/7 prediction picture"
$BIN/onebev-predict --checkpoint "$OUT/run/last.pt" --data "$OUT/nuscenes360" --split mini_val --index 0 \
    --out "$OUT/prediction.png"

printf '\nDemo outputs in %s/:\n' "$OUT"
ls -1 "$OUT"/*.png "$OUT"/eval.json
$BIN/python - "$OUT/eval.json" <<'SCORES'
import json, sys
report = json.load(open(sys.argv[1]))
model, prior = report["miou@max"], report["prior"]["miou@max"]
print(f"mini_val mIoU@max: tiny model ({report['checkpoint']}) {100 * model:.1f}, "
      f"prior baseline {100 * prior:.1f} ({model / prior:.2f}x)")
SCORES
