#!/usr/bin/env bash
# The shipped LEAP hand nets (collect/teleop/collision/weights/leap_right.pt, its manifest and its
# .safetensors copy),
# made again from nothing by the recipe that made them: exact labels, then the CPN and CCN in
# rounds. Each `train` without --out writes the shipped file (the next step reads it).
# Cost on a 2-core machine, from the rounds' own timings: about 3.5 h of generating, 7 h of training.
# docs/training-the-hand-nets.md says what each step does; the manifest records every step's data.
#
#   bash tools/train_leap_right.sh            # DATA=datasets/collision by default
set -euo pipefail
cd "$(dirname "$0")/.."
COLLECT=${COLLECT:-.venv/bin/collect}
DATA=${DATA:-datasets/collision}
SHIPPED=collect/teleop/collision/weights/leap_right.pt
mkdir -p "$DATA"

"$COLLECT" train-collision generate --out "$DATA"/train.npz
for s in 1 2; do "$COLLECT" train-collision generate --seed $s --uniform 30000 --boundary 300000 --glove 30000 \
    --group-boundary 540000 --out "$DATA"/more$s.npz; done
"$COLLECT" train-collision generate --seed 3 --uniform 0 --boundary 300000 --glove 0 --group-boundary 600000 \
    --jitter 0.005 --jitter 0.01 --jitter 0.02 --out "$DATA"/close3.npz
"$COLLECT" train-collision generate --seed 4 --uniform 0 --boundary 600000 --glove 0 --group-boundary 300000 \
    --boundary-group 5 --boundary-group 6 --boundary-group 8 --boundary-group 10 --out "$DATA"/pairs4.npz
"$COLLECT" train-collision train --data "$DATA"/train.npz --data "$DATA"/more1.npz \
    --data "$DATA"/more2.npz --data "$DATA"/close3.npz --data "$DATA"/pairs4.npz
"$COLLECT" train-collision generate --seed 5 --uniform 0 --boundary 0 --glove 0 --group-boundary 1200000 \
    --boundary-group 5 --boundary-group 5 --boundary-group 5 --boundary-group 8 --boundary-group 8 \
    --boundary-group 6 --boundary-group 10 --out "$DATA"/heavy5.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --cpn-group 5 --cpn-group 8 \
    --data "$DATA"/train.npz --data "$DATA"/more1.npz --data "$DATA"/more2.npz \
    --data "$DATA"/close3.npz --data "$DATA"/pairs4.npz --data "$DATA"/heavy5.npz
"$COLLECT" train-collision generate --seed 6 --uniform 0 --boundary 1500000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound6.npz
for s in 7 8; do "$COLLECT" train-collision generate --seed $s --uniform 0 --boundary 3000000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound$s.npz; done
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --cpn-group 5 --cpn-group 6 \
    --cpn-warm --cpn-lr 3e-3 --cpn-pair-epochs 20 --data "$DATA"/bound6.npz \
    --data "$DATA"/bound7.npz --data "$DATA"/bound8.npz --out "$DATA"/stage.pt
"$COLLECT" train-collision train --cpn-from "$DATA"/stage.pt --data "$DATA"/train.npz \
    --data "$DATA"/bound6.npz
for s in 9 10; do "$COLLECT" train-collision generate --seed $s --uniform 0 --boundary 3000000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound$s.npz; done
"$COLLECT" train-collision generate --seed 11 --uniform 0 --boundary 1500000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound11.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --cpn-group 5 --cpn-group 6 \
    --cpn-warm --cpn-lr 3e-3 --cpn-pair-epochs 20 --keep-ccn --data "$DATA"/bound9.npz \
    --data "$DATA"/bound10.npz --data "$DATA"/bound11.npz --out "$DATA"/stage2.pt
"$COLLECT" train-collision train --cpn-from "$DATA"/stage2.pt --data "$DATA"/train.npz \
    --data "$DATA"/bound11.npz
"$COLLECT" train-collision generate --seed 12 --uniform 0 --boundary 3000000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound12.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --data "$DATA"/train.npz \
    --data "$DATA"/bound12.npz --beta 0.01 --ccn-epochs 150 --ccn-margin 0.7 --workers 1
"$COLLECT" train-collision generate --seed 14 --uniform 0 --boundary 3000000 --glove 0 --group-boundary 0 \
    --out "$DATA"/bound14.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --cpn-group 5 --cpn-group 8 \
    --cpn-group-hidden 5=256 --cpn-group-hidden 8=256 --cpn-warm --cpn-lr 3e-3 --cpn-pair-epochs 40 --keep-ccn \
    --seed 7 --data "$DATA"/bound14.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --cpn-group 6 \
    --cpn-group-hidden 6=256 --cpn-warm --cpn-lr 3e-3 --cpn-pair-epochs 40 --keep-ccn --seed 7 \
    --data "$DATA"/bound14.npz
"$COLLECT" train-collision train --cpn-from "$SHIPPED" --ccn-warm --ccn-epochs 100 \
    --ccn-lr 1e-3 --beta 0.005 --ccn-margin 0.7 --workers 1 --seed 7 --data "$DATA"/train.npz \
    --data "$DATA"/bound14.npz --out "$DATA"/ccn_beta005.pt
"$COLLECT" train-collision train --cpn-from "$DATA"/ccn_beta005.pt --ccn-warm --ccn-epochs 60 \
    --ccn-lr 1e-3 --beta 0.003 --ccn-margin 0.7 --workers 1 --seed 8 --data "$DATA"/train.npz \
    --data "$DATA"/bound14.npz
