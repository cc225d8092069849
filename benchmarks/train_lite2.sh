#!/bin/bash
# The 8-object `lite2` pose network (EfficientNet-Lite2 from ImageNet) on this CPU, a run that spans
# sessions: its recipe, its snapshots and the rule that judges them, kept in the repository because a
# new machine comes up without /work/runs (stop 42 lost a 9,500-iteration run that way).
#
#   bash benchmarks/make_data.sh splits $D; (tt9, tq: make_data.sh train / study)   # the renders, first
#   bash benchmarks/train_lite2.sh train         # stage 1, 12,000 iterations; run again to continue (--resume)
#   bash benchmarks/train_lite2.sh finetune      # then 6,000 iterations at lr 1e-4 on lmo8's fine-tune renders, into $RUN/ft
#   bash benchmarks/train_lite2.sh snap TAG      # the stage-1 checkpoint now, 1 stage-2 iteration, a heatmap bundle
#   bash benchmarks/train_lite2.sh rule TAG DIR  # the network alone on the rule's splits and the photographs
#   bash benchmarks/train_lite2.sh bundle DIR    # the finished run as a bundle in DIR/lmo8, with lmo8's runtime choices
#   bash benchmarks/train_lite2.sh full TAG DIR [FLAG...]  # the default path (or with sixd bop's FLAGs) on the rule's
#                                                # splits (GT-like masks) and the photographs
#   bash benchmarks/train_lite2.sh stage2        # the denoiser from scratch, 600 iterations (l1, anchored, as lmo8 began), after stage 1
#
# rule: `sixd bop` with heatmap argmax, 1 view, no refinement (the render splits from their GT boxes, the
# photographs from CosyPose's), `sixd eval`; one line a TAG in $RUN/ev/summary.txt (ADD(-S) % at 0.1 d).
# Other runs of the same shape take CONFIG (lite2), FREEZE (4), SEED (41) and DATA (the stage-1 and stage-2
# renders: "$D/tt9 $D/tq"), e.g. stop 46's plan, lite on table renders from ImageNet (make_data.sh study: tst, tst2):
#   CONFIG=lite FREEZE=3 DATA="$D/tst $D/tst2" RUN=/work/runs/lmo9 ITERS=20000 bash benchmarks/train_lite2.sh train
# Settings (environment): D data (/work/data), RUN run folder (/work/runs/lite2), M LM-O models
# (../shared/data/lmo/models), ITERS (12000), FT_ITERS (6000), S2_ITERS (600), SRC ($RUN/run). Stage 1 is fp32 (`--no-bf16`: bf16 is slower
# on CPUs without AMX) at 0.29-0.85 s a step of 32 ROIs on 2 cores (1-2.8 h; 79 min on the machine of stop 42).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
D=${D:-/work/data}; RUN=${RUN:-/work/runs/lite2}; M=${M:-$ROOT/../shared/data/lmo/models}
LMO=$ROOT/../shared/data/lmo
OBJ="--obj ape --obj can --obj cat --obj driller --obj duck --obj eggbox --obj glue --obj holepuncher"
SRC=${SRC:-$RUN/run}    # the run that stage2, snap and bundle take (SRC=$RUN/ft: the fine-tune)
CONFIG=${CONFIG:-lite2}; FREEZE=${FREEZE:-4}; SEED=${SEED:-41}; DATA=${DATA:-"$D/tt9 $D/tq"}
WHAT=${1:-}
usage() { echo "usage: train_lite2.sh train|finetune|stage2|snap TAG|bundle DIR|rule TAG BUNDLES_DIR|full TAG BUNDLES_DIR [FLAG...]"; exit 2; }
case "$WHAT" in snap|bundle) [ -n "${2:-}" ] || usage;; rule|full) [ -n "${3:-}" ] || usage;; train|finetune|stage2) ;; *) usage;; esac
mkdir -p "$RUN"
case "$WHAT" in
train)
  X=; [ -f "$RUN/run/stage1.pt" ] && X=--resume
  sixd train $DATA $OBJ --models-dir "$M" --out "$RUN/run" --config "$CONFIG" --stage 1 \
    --stage1-iters "${ITERS:-12000}" --batch 32 --seed "$SEED" --occlude 0.3 --min-visib 0.15 --no-bf16 --freeze-blocks "$FREEZE" $X ;;
finetune)   # lmo8's occlusion fine-tune (ft3) on the lite2 network: tt9, tt9c, tl, tto (make_data.sh train) + tq
  if [ -f "$RUN/ft/stage1.pt" ]; then X=(--resume); else X=(--init-from "$RUN/run/stage1.pt"); fi
  sixd train "$D/tt9" "$D/tt9c" "$D/tl" "$D/tto" "$D/tq" $OBJ --models-dir "$M" --out "$RUN/ft" --config "$CONFIG" --stage 1 \
    --stage1-iters "${FT_ITERS:-6000}" --lr 1e-4 --batch 32 --seed 1 --occlude 0.3 --min-visib 0.15 --no-bf16 \
    --freeze-blocks "$FREEZE" "${X[@]}" ;;
stage2)
  X=; [ -f "$SRC/stage2.pt" ] && X=--resume
  sixd train $DATA $OBJ --models-dir "$M" --out "$SRC" --config "$CONFIG" --stage 2 \
    --stage2-iters "${S2_ITERS:-600}" --lr 1e-3 --batch 32 --min-visib 0.15 --no-bf16 \
    --step-anchor --stage2-loss l1 --stage2-last-fraction 0.5 $X ;;
snap)
  T=$2; S=$RUN/snaps/$T; rm -rf "$S"; mkdir -p "$S/run"
  cp "$SRC/stage1.pt" "$S/run/"; cp "$SRC/"*.json "$S/run/" 2>/dev/null || true
  sixd train ${DATA##* } $OBJ --models-dir "$M" --out "$S/run" --config "$CONFIG" --stage 2 --stage2-iters 1 --batch 8 \
    --no-bf16 > "$S/stage2.log" 2>&1
  sixd export "$S/run/stage2.pt" --out "$S/b/$(basename "$CONFIG" .json)" --default-mode heatmap --views 1 > "$S/export.log" 2>&1
  echo "$S/b" ;;
bundle)
  O=$2
  sixd export "$SRC/stage2.pt" --out "$O/lmo8"
  sixd configure "$O/lmo8" --views 11 --diffusion-views 11 --steps 1 --default-mode diffusion --translation size_head \
    --edge-models "$M" --edge-faces 3000 --refine ;;
rule|full)
  T=$2; B=$3
  E=$RUN/ev/$WHAT-$T; mkdir -p "$E"; line="$WHAT $T"
  for s in tt_test ttc_test tto_test photographs; do
    if [ $s = photographs ]; then R=$LMO; DT=$LMO/detections/cosypose-maskrcnn-pbr_lmo-test.json
    elif [ $WHAT = rule ]; then R=$D/$s; DT=$R/detections_gt.json
    else R=$D/$s; DT=$R/detections_gt_masks.json; fi
    if [ $WHAT = rule ]; then F="--no-refine --views 1 --no-diffusion"; else F=; fi
    sixd bop "$R" --detections "$DT" --out "$E/$s.csv" --model-dir "$B" $F "${@:4}" > "$E/$s.bop.log" 2>&1
    sixd eval "$E/$s.csv" --dataset "$R" --json "$E/$s.json" > "$E/$s.eval.txt" 2>&1
    line="$line $s=$(python -c "import json,sys; print(round(json.load(open(sys.argv[1]))['mean']['add_s_01d'], 2))" "$E/$s.json")"
  done
  echo "$line" | tee -a "$RUN/ev/summary.txt" ;;
esac
