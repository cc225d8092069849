#!/bin/bash
# The held-out render splits that choose the shipped models (README, "Accuracy, as measured"), rebuilt
# from their commands: every image depends only on (seed, scene id, image id), so a new machine gets
# the same images. Rebuilt on a fresh machine this way, the shipped lmo8 measured 27.77 % on ttc_test
# (diffusion path; 27.8 in its record) and the shipped detector's verified top-1 recall 82.9 / 80.1 on
# ttc_test / tl_test, as recorded.
#
#   bash benchmarks/make_splits.sh OUT_DIR [MODELS_DIR]      # about 6 min on 2 cores
#
# Needs the `train` extra (sixd synth), OUT_DIR/bg (`python -m sixd_models.backgrounds`, README) and,
# for tm_test, OUT_DIR/meshes (pybullet_data's meshes, README "Distractor meshes").
set -euo pipefail
D=${1:?usage: make_splits.sh OUT_DIR [MODELS_DIR]}
M=${2:-$(dirname "$0")/../../shared/data/lmo/models}
[ -d "$D/bg" ] || { echo "error: $D/bg missing: build it first (python -m sixd_models.backgrounds --out $D/bg --from ...)"; exit 2; }
O="--obj 1 --obj 5 --obj 6 --obj 8 --obj 9 --obj 10 --obj 11 --obj 12"
C="--per-image 6 --distractors 5 --backgrounds $D/bg --poses tabletop --split test"
split() { local out=$1; shift; [ -f "$D/$out/test_targets_bop19.json" ] && return; sixd synth "$M" $O $C --out "$D/$out" "$@"; }
split tt_test  --n 300 --seed 779                                      # clean tabletop
split ttc_test --n 200 --seed 997 --cluster 0.7                        # targets hiding each other
split tto_test --n 200 --seed 991 --cluster 0.7 --clutter 12 --photo-fraction 0.8 --occluders 0.7   # front occlusion
split tl_test  --n 200 --seed 787 --cluster 0.5 --clutter 12 --photo-fraction 0.8                  # cluttered
if [ -d "$D/meshes" ]; then
  split tm_test --n 200 --seed 983 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"
else
  echo "note: $D/meshes missing: tm_test not built"
fi
echo "held-out splits in $D"
