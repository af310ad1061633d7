#!/usr/bin/env bash
# Rebuild the shipped models i2j/weights/ccr-real.pt and i2j/weights/sim.pt (docs/sensor.md).
#
#   scripts/train_shipped.sh CCR_SRC [WORK]
#
# CCR_SRC: the publisher's photographs (folder with imgs/ and labels.csv); WORK: a scratch folder
# outside the checkout (default $TMPDIR/i2j-shipped). About 3 + 16 minutes at low load, several times that on 2 shared CPU cores.
set -euo pipefail
SRC=${1:?usage: scripts/train_shipped.sh CCR_SRC [WORK]}
WORK=${2:-${TMPDIR:-/tmp}/i2j-shipped}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$WORK"

# ccr-real: the recipe chosen on the split 0:700 / 700:800 (docs/sensor.md), trained on all 800.
[ -d "$WORK/ccr-real" ] || i2j dataset import --format ccr "$SRC" --out "$WORK/ccr-real"
i2j train --data "$WORK/ccr-real" --out "$WORK/ccr-real.pt" --train-range 0:800 \
    --input 64x48 --crop 0.25,0,1,0.8 --halflife 150 --augment none --jitter 0 --epochs 30 \
    --forward-block 100 --forward-correction sides --threads 1 --seed 0
python -c "from i2j.checkpoint import strip_training_state as s; s('$WORK/ccr-real.pt', '$ROOT/i2j/weights/ccr-real.pt')"

# sim: 4000 frames of the simulated rig's own camera (480x330, as the loop sees it), true joint values;
# three fast members (an ensemble) trained on b's visible coordinate (--slack sim: the arm's slack
# zones collapsed), the paper's perturbations as augmentation (the hostile camera of bench loop), a
# value map, the way back to b and σ per band of the reading fitted on the last 300 (docs/sensor.md,
# "The sim model"). About 15 minutes on 2 threads at low load.
[ -d "$WORK/sim-plain" ] || i2j dataset simulate --out "$WORK/sim-plain" --n 4000 --seed 10
i2j train --data "$WORK/sim-plain" --out "$WORK/sim.pt" --arch fast_ensemble --members 3 --labels true \
    --train-range 0:3700 --val-range 3700:4000 --input 144x96 --halflife 0 --augment all --jitter 0 \
    --value-map 40 --sigma-bins 8 --slack sim --epochs 40 --threads 2 --seed 0
# then the coupled map (i2j.coupled_map: each joint's reading corrected by both joints' readings),
# fitted on 3000 frames of another seed, which the network never saw. About 20 s.
[ -d "$WORK/sim-coupled" ] || i2j dataset simulate --out "$WORK/sim-coupled" --n 3000 --seed 12
i2j coupled-map --model "$WORK/sim.pt" --data "$WORK/sim-coupled" --out "$WORK/sim-coupled.pt"
python -c "from i2j.checkpoint import strip_training_state as s; s('$WORK/sim-coupled.pt', '$ROOT/i2j/weights/sim.pt')"
ls -l "$ROOT/i2j/weights"
