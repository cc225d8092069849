#!/bin/bash
# The training renders of the shipped lmo8 and lmo-detector (their manifests' `data` and `data_note`),
# rebuilt from their commands: each image depends only on (seed, scene id, image id).
#
#   bash benchmarks/make_training_data.sh OUT_DIR [MODELS_DIR]     # about 1.5 h on 2 cores for all
#   DRY=1 bash benchmarks/make_training_data.sh OUT_DIR            # print the commands only
#
# Needs the `train` extra (sixd synth), OUT_DIR/bg and OUT_DIR/meshes as for make_splits.sh. A folder
# whose scene is complete (OUT/train/SCENE/scene_gt.json) is skipped, so the script can be rerun.
set -euo pipefail
D=${1:?usage: make_training_data.sh OUT_DIR [MODELS_DIR]}
M=${2:-$(dirname "$0")/../../shared/data/lmo/models}
[ -d "$D/bg" ] || { echo "error: $D/bg missing: build it first (python -m sixd_models.backgrounds --out $D/bg --from ...)"; exit 2; }
O="--obj 1 --obj 5 --obj 6 --obj 8 --obj 9 --obj 10 --obj 11 --obj 12"
C="--per-image 6 --distractors 5 --backgrounds $D/bg --poses tabletop"
scene() {   # scene OUT SCENE_ID ARGS...
  local out=$1 s=$2; shift 2
  [ -f "$D/$out/train/$(printf %06d "$s")/scene_gt.json" ] && return
  if [ -n "${DRY:-}" ]; then echo sixd synth "$M" $O $C --out "$D/$out" --scene-id "$s" "$@"; return; fi
  sixd synth "$M" $O $C --out "$D/$out" --scene-id "$s" "$@"
}
for s in 0 1 2; do scene tt9 $s --n 3000 --seed 61; done                                   # tabletop
scene tt9c 0 --n 2500 --seed 63 --cluster 0.7                                              # targets hiding each other
for s in 0 1; do scene tl $s --n 1500 --seed 71 --cluster 0.5 --clutter 12 --photo-fraction 0.8; done      # cluttered
for s in 0 1; do scene tto $s --n 1500 --seed 73 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5; done
if [ -d "$D/meshes" ]; then                                                                # the detector's mesh renders
  for s in 0 1; do scene tm $s --n 1000 --seed 81 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"; done
else
  echo "note: $D/meshes missing: tm not built"
fi
echo "training renders in $D"
