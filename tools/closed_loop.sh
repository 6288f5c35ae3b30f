#!/usr/bin/env bash
# The worked example end to end on the physics sim rig: scripted demos -> LeRobot dataset ->
# lerobot-train -> collect eval -> collect stats. On a 2-core CPU the training is hours; where a
# GPU exists, DEVICE=cuda. Every figure the closing note reports comes out of this run's files:
# the eval sessions' outcomes (collect stats) and lerobot-train's own log.
#
#   bash tools/closed_loop.sh                                   # 50 demos, 96x96, ACT, 20 eval episodes
#   DEMOS=2 STEPS=4 EVAL=1 bash tools/closed_loop.sh            # the whole path in a few minutes
#   FROM=train OBS=state bash tools/closed_loop.sh              # retrain on the demos already there
#   OBS=state bash tools/closed_loop.sh                         # joints + the objects' poses, no images:
#                                                               # the low-dim recipe that trains on a CPU
set -euo pipefail
cd "$(dirname "$0")/.."
COLLECT=${COLLECT:-.venv/bin/collect}
TRAIN=${TRAIN:-.venv/bin/lerobot-train}
TASK=${TASK:-pick_place}
DEMOS=${DEMOS:-50}
STEPS=${STEPS:-20000}
EVAL=${EVAL:-20}
DEVICE=${DEVICE:-cpu}
SPEED=${SPEED:-5}
BATCH=${BATCH:-8}
OUT=${OUT:-outputs/closed_loop}
OBS=${OBS:-images}
EVAL_SPEED=${EVAL_SPEED:-1}
if [ "$OBS" = state ]; then
    VIEWS=(--cameras none --with-sim-state)
    # A small ACT: two input tokens (joints, object poses) need no ResNet, no 512-wide model and, for
    # one scripted operator's demos, no VAE; a CPU trains it at a few steps a second. Temporal
    # ensembling (a new chunk every frame, averaged) keeps it closed loop.
    POLICY=(--policy.dim_model=128 --policy.n_heads=4 --policy.dim_feedforward=512 --policy.n_encoder_layers=2
        --policy.use_vae=false --policy.chunk_size=20 --policy.n_action_steps=1 --policy.temporal_ensemble_coeff=0.01
        --policy.optimizer_lr=1e-4)
    WORKERS=${WORKERS:-1}
else
    VIEWS=(--image-size 96x96 --cameras top_down,third_person)
    POLICY=(--policy.pretrained_backbone_weights=null)
fi
FROM=${FROM:-record}  # train: keep $OUT's demos and dataset, train and evaluate again
export HF_HUB_OFFLINE=1

t0=$(date +%s)
if [ "$FROM" = record ]; then
    rm -rf "$OUT"
    mkdir -p "$OUT"
    "$COLLECT" record --task "$TASK" --episodes "$DEMOS" --speed "$SPEED" --out "$OUT/demos" \
        --rig tests/data/small_cameras.toml --no-viewer
    "$COLLECT" export --format lerobot --out "$OUT/dataset" "$OUT/demos" --task "$TASK" --only-success \
        "${VIEWS[@]}" --fps 15
else
    rm -rf "$OUT/train" "$OUT/report"
    find "$OUT/demos" -maxdepth 1 -name '*_policy_policy' -exec rm -rf {} +  # the previous evaluation
fi
t1=$(date +%s)
"$TRAIN" --dataset.repo_id=local/closed_loop --dataset.root="$OUT/dataset" --policy.type=act \
    --policy.device="$DEVICE" --policy.push_to_hub=false --output_dir="$OUT/train" --steps="$STEPS" \
    --batch_size="$BATCH" --save_freq="$STEPS" --wandb.enable=false --num_workers="${WORKERS:-2}" "${POLICY[@]}"
t2=$(date +%s)
"$COLLECT" eval --policy "$OUT/train" --task "$TASK" --episodes "$EVAL" --device "$DEVICE" \
    --rig tests/data/small_cameras.toml --out "$OUT/demos" --speed "$EVAL_SPEED" --no-viewer
t3=$(date +%s)
"$COLLECT" stats "$OUT/demos" --out "$OUT/report"
echo "closed loop ($OBS): $DEMOS demos, $STEPS steps on $DEVICE; record+export $((t1 - t0)) s, train $((t2 - t1)) s, eval $((t3 - t2)) s; report $OUT/report/index.md"
