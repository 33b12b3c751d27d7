#!/usr/bin/env bash
# The main job: what the README's first command runs after setup.
set -euo pipefail
out=${1:-runs/demo}
bin=.venv/bin
mkdir -p "$out"
"$bin/kinlearn" robots
echo "demo: more steps arrive with collect, fit and execute"
