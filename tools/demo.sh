#!/usr/bin/env bash
# The main job (the README's first command runs it after setup): on the simulated
# iiwa14, collect a paper-size dataset, fit the default AugNet, execute the shipped
# infinity path open loop, and print the paper's metrics and where the plots are.
set -euo pipefail
out=${1:-runs/demo}
bin=${KINLEARN_BIN:-.venv/bin}
mkdir -p "$out"
start=$(date +%s)
echo "== kinlearn demo: collect -> fit -> execute on the simulated iiwa14 (output in $out)"
"$bin/kinlearn" collect --robot iiwa14 -o "$out/data" --force --plot
"$bin/kinlearn" fit "$out/data" -o "$out/model" --force
"$bin/kinlearn" execute robots/iiwa14/paths/infinity.yaml --model "$out/model" -o "$out/run" --force --plot
echo "== demo finished in $(( $(date +%s) - start )) s; dataset $out/data, model $out/model, run $out/run"
