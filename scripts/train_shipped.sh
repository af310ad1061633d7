#!/usr/bin/env bash
# Rebuild the shipped models i2j/weights/ccr-real.pt and i2j/weights/sim.pt (docs/sensor.md).
#
#   scripts/train_shipped.sh CCR_SRC [WORK]
#
# CCR_SRC: the publisher's photographs (folder with imgs/ and labels.csv); WORK: a scratch folder
# outside the checkout (default $TMPDIR/i2j-shipped). About 2 + 15 minutes at low load, several times that on 2 shared CPU cores.
set -euo pipefail
SRC=${1:?usage: scripts/train_shipped.sh CCR_SRC [WORK]}
WORK=${2:-${TMPDIR:-/tmp}/i2j-shipped}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$WORK"

# ccr-real: the recipe chosen on the split 0:700 / 700:800 (docs/sensor.md), trained on all 800.
[ -d "$WORK/ccr-real" ] || i2j dataset import --format ccr "$SRC" --out "$WORK/ccr-real"
i2j train --data "$WORK/ccr-real" --out "$WORK/ccr-real.pt" --train-range 0:800 \
    --input 64x48 --crop 0.25,0,1,0.8 --halflife 150 --augment none --jitter 0 --epochs 30 \
    --forward-block 100 --threads 1 --seed 0
python -c "from i2j.checkpoint import strip_training_state as s; s('$WORK/ccr-real.pt', '$ROOT/i2j/weights/ccr-real.pt')"

# sim: 2000 frames of the simulated rig with domain randomisation, scored on the true joint values.
[ -d "$WORK/sim" ] || i2j dataset simulate --out "$WORK/sim" --n 2000 --seed 0 --randomize
i2j train --data "$WORK/sim" --out "$WORK/sim.pt" --labels true --train-range 0:1800 --val-range 1800:2000 \
    --input 96x64 --halflife 0 --epochs 40 --threads 1 --seed 0
python -c "from i2j.checkpoint import strip_training_state as s; s('$WORK/sim.pt', '$ROOT/i2j/weights/sim.pt')"
ls -l "$ROOT/i2j/weights"
