#!/usr/bin/env bash
# Rebuild the shipped models i2j/weights/ccr-real.pt and i2j/weights/sim.pt (docs/sensor.md); the
# recipes are the presets ccr-real and sim (i2j/learn/presets.py).
#
#   scripts/train_shipped.sh CCR_SRC [WORK] [all|ccr-real|sim]
#
# CCR_SRC: the publisher's photographs (folder with imgs/ and labels.csv); WORK: a scratch folder
# outside the checkout (default $TMPDIR/i2j-shipped); the third argument rebuilds one model only.
# About 2 + 16 minutes at low load (ccr-real: five trainings of five networks on 100 photographs on
# one thread, the final one and four at pseudo-origins for its σ), several times that on 2 shared
# CPU cores.
set -euo pipefail
SRC=${1:?usage: scripts/train_shipped.sh CCR_SRC [WORK]}
WORK=${2:-${TMPDIR:-/tmp}/i2j-shipped}
WHICH=${3:-all}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$WORK"
strip() { python -c "from i2j.sensor.checkpoint import strip_training_state as s; s('$1', '$2')"; }

# ccr-real: the preset's recipe on all 800 photographs (the newest 100 train it; all but the first
# 550 calibrate its σ on forward errors).
if [ "$WHICH" != sim ]; then
[ -d "$WORK/ccr-real" ] || i2j dataset import --format ccr "$SRC" --out "$WORK/ccr-real"
i2j train --preset ccr-real --data "$WORK/ccr-real" --out "$WORK/ccr-real.pt"
strip "$WORK/ccr-real.pt" "$ROOT/i2j/weights/ccr-real.pt"
fi
[ "$WHICH" = ccr-real ] && { ls -l "$ROOT/i2j/weights"; exit 0; }

# sim: 4000 frames of the simulated rig's own camera, the last 300 validating; then the coupled map
# fitted on 3000 frames of another seed, which the network never saw.
[ -d "$WORK/sim-plain" ] || i2j dataset simulate --out "$WORK/sim-plain" --n 4000 --seed 10
i2j train --preset sim --data "$WORK/sim-plain" --out "$WORK/sim.pt" --train-range 0:3700 --val-range 3700:4000
[ -d "$WORK/sim-coupled" ] || i2j dataset simulate --out "$WORK/sim-coupled" --n 3000 --seed 12
i2j coupled-map --model "$WORK/sim.pt" --data "$WORK/sim-coupled" --out "$WORK/sim-coupled.pt"
strip "$WORK/sim-coupled.pt" "$ROOT/i2j/weights/sim.pt"
ls -l "$ROOT/i2j/weights"
