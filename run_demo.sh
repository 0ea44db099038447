#!/usr/bin/env bash
# The main job on the embedded default data (the synthetic talker), after set-up:
#   1. generate sessions a and b (set-up) and inspect them
#   2. calibrate the region model on session a (CPQR, k = 10, sentences 1-30)
#   3. compare the selectors on sessions a and b (the paper's Table 1)
#   4. region maps
#   5. convert held-out sentences of session b into a replay log
#   6. replay it through `facestream serve` into a local OSC receiver (oscdump)
#   7. render a side-by-side clip of a held-out sentence
# Everything lands in out/.
set -euo pipefail
cd "$(dirname "$0")"
./setup.sh
fs=.venv/bin/facestream
# out/ belongs to the demo: start clean so every run writes the same files.
rm -rf out
mkdir -p out

step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }

step "1. inspect the synthetic sessions"
$fs inspect --brief data/synth/a data/synth/b
$fs inspect data/synth/a/s01.c3d

step "2. calibrate on session a (sentences 1-30 train, 31-50 held out)"
$fs calibrate data/synth/a --k 10 --method cpqr --out out/model.npz --json out/report.json

step "3. compare the selectors on sessions a and b"
$fs compare data/synth/a data/synth/b --k 10 --json out/compare.json --plots out/compare_plots

step "4. region maps"
$fs regions out/model.npz --out out/regions

step "5. replay log of session b, held-out sentences 31-50"
$fs stream-log --model out/model.npz --input data/synth/b --sentences 31-50 --out out/session_b_31-50.log

step "6. replay through the server into a local OSC receiver"
osc_port=9000
receiver_pid=""
if command -v oscdump >/dev/null 2>&1; then
  oscdump -L "$osc_port" > out/oscdump.txt 2>&1 &
  receiver_pid=$!
  sleep 0.5
else
  echo "oscdump (liblo-tools) not found: sending to 127.0.0.1:$osc_port without a receiver"
fi
$fs serve --model out/model.npz --source "replay://out/session_b_31-50.log?speed=4" \
  --osc 127.0.0.1:$osc_port --record out/served_session.log
if [ -n "$receiver_pid" ]; then
  sleep 0.3; kill "$receiver_pid" 2>/dev/null || true; wait "$receiver_pid" 2>/dev/null || true
  echo "oscdump received $(grep -c '/face/markers' out/oscdump.txt || true) /face/markers messages (out/oscdump.txt)"
fi

step "7. render a held-out sentence, selected-marker drive beside the ground truth"
$fs render --model out/model.npz --input data/synth/a/s31.c3d --side-by-side --camera three-quarter \
  --size 384 --out out/s31_side_by_side.mp4

step "done: see out/"
ls -l out
