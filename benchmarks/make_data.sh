#!/bin/bash
# The renders the shipped models were chosen on (splits) and trained on (train), rebuilt from their
# commands: every image depends only on (seed, scene id, image id), so a new machine gets the same
# images. Rebuilt on a fresh machine this way, the shipped lmo8 measured 27.77 % on ttc_test
# (diffusion path; 27.8 in its record) and the detector's verified top-1 recall 82.9 / 80.1 on
# ttc_test / tl_test, as recorded.
#
#   bash benchmarks/make_data.sh splits OUT_DIR [MODELS_DIR]   # the 6 held-out splits, about 6 min on 2 cores
#   bash benchmarks/make_data.sh train OUT_DIR [MODELS_DIR]    # lmo8's and the detector's training renders, about 2 h
#   bash benchmarks/make_data.sh study OUT_DIR [MODELS_DIR]    # the renders of the stops' studies not shipped (tp, tq, tq_test, tsc_test, th_test, thl, td_test, thd, tsh_test, ttb_test, ttbs_test, tlp_test, top_test)
#   DRY=1 bash benchmarks/make_data.sh train OUT_DIR           # print the commands only
#
# Needs the `train` extra (sixd synth), OUT_DIR/bg (`python -m sixd_models.backgrounds`, README) and,
# for tm_test / tm, OUT_DIR/meshes (pybullet_data's meshes, README "Distractor meshes"). A split or
# scene already written (its test_targets_bop19.json / scene_gt.json) is skipped, so it can be rerun.
set -euo pipefail
WHAT=${1:-}; D=${2:-}
case "$WHAT" in splits|train|study) ;; *) WHAT=;; esac
[ -n "$WHAT" ] && [ -n "$D" ] || { echo "usage: make_data.sh splits|train|study OUT_DIR [MODELS_DIR]"; exit 2; }
M=${3:-$(dirname "$0")/../../shared/data/lmo/models}
[ -d "$D/bg" ] || { echo "error: $D/bg missing: build it first (python -m sixd_models.backgrounds --out $D/bg --from ...)"; exit 2; }
O="--obj 1 --obj 5 --obj 6 --obj 8 --obj 9 --obj 10 --obj 11 --obj 12"
C="--per-image 6 --distractors 5 --backgrounds $D/bg --poses tabletop"
synth() {   # synth DONE_FILE OUT ARGS...: one sixd synth run unless DONE_FILE exists
  local done=$1 out=$2; shift 2
  [ -f "$done" ] && return
  if [ -n "${DRY:-}" ]; then echo sixd synth "$M" $O $C --out "$D/$out" "$@"; return; fi
  sixd synth "$M" $O $C --out "$D/$out" "$@"
}
split() { local out=$1; shift; synth "$D/$out/test_targets_bop19.json" "$out" --split test "$@"; }
scene() { local out=$1 s=$2; shift 2; synth "$D/$out/train/$(printf %06d "$s")/scene_gt.json" "$out" --scene-id "$s" "$@"; }
MESH=$([ -d "$D/meshes" ] && echo yes || { echo "note: $D/meshes missing: the mesh-distractor renders are not built" >&2; echo; })
if [ "$WHAT" = splits ]; then
  split tt_test  --n 300 --seed 779                                      # clean tabletop
  split ttc_test --n 200 --seed 997 --cluster 0.7                        # targets hiding each other
  split tto_test --n 200 --seed 991 --cluster 0.7 --clutter 12 --photo-fraction 0.8 --occluders 0.7   # front occlusion
  split tl_test  --n 200 --seed 787 --cluster 0.5 --clutter 12 --photo-fraction 0.8                  # cluttered
  [ -n "$MESH" ] && split tm_test --n 200 --seed 983 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"
  # look-alikes: distractors in the objects' colours (the photographs' false positives)
  [ -n "$MESH" ] && split tcf_test --n 200 --seed 977 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes" --confusers 0.7
elif [ "$WHAT" = study ]; then
  [ -n "$MESH" ] || { echo "error: study renders need $D/meshes"; exit 2; }
  P="--cluster 0.9 --clutter 12 --photo-fraction 0.8 --occluders 0.3 --distractor-meshes $D/meshes"
  for s in 0 1; do scene tp $s --n 1000 --seed 91 --per-image 8 $P; done                 # dense piles of all 8
  Q="--per-image 8 --cluster 0.7 --clutter 12 --photo-fraction 0.8 --occluders 0.3 --distractor-meshes $D/meshes --table 0.8"
  for s in 0 1; do scene tq $s --n 600 --seed 93 $Q; done                                 # on a table plane
  split tq_test --n 200 --seed 995 $Q
  # LM-O-like tables: 6-8 targets an image, all on one table plane (the support-plane study)
  split tsc_test --n 200 --seed 1001 --per-image 8 --min-per-image 6 --cluster 0.7 --clutter 12 --photo-fraction 0.8 --occluders 0.3 --distractor-meshes $D/meshes --table 1.0
  # hard lights (stop 43): tt_test's recipe and seed lit hard, and the fine-tune renders thl (half of them lit hard)
  split th_test --n 300 --seed 779 --harsh-light 1.0
  scene thl 0 --n 3000 --seed 161 --harsh-light 0.5
  scene thl 1 --n 1500 --seed 173 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5 --harsh-light 0.5
  scene thl 2 --n 1500 --seed 163 --cluster 0.7 --harsh-light 0.5
  # surface detail fixed to the objects (stop 44): tt_test's recipe and seed with detail on every target,
  # and thl's renders with detail on half the targets (thd)
  split td_test --n 300 --seed 779 --detail 1.0
  scene thd 0 --n 3000 --seed 161 --harsh-light 0.5 --detail 0.5
  scene thd 1 --n 1500 --seed 173 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5 --harsh-light 0.5 --detail 0.5
  scene thd 2 --n 1500 --seed 163 --cluster 0.7 --harsh-light 0.5 --detail 0.5
  # cast shadows and plain-coloured clutter (stop 46): the same scenes with and without each
  split tsh_test  --n 300 --seed 779 --shadows 1.0                                        # tt_test's, shadowed
  split ttb_test  --n 200 --seed 1003 --table 1.0 --cluster 0.7                           # on a table plane
  split ttbs_test --n 200 --seed 1003 --table 1.0 --cluster 0.7 --shadows 1.0              # the same, shadowed
  split tlp_test  --n 200 --seed 787 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --plain-clutter 1.0   # tl_test's
  split top_test  --n 200 --seed 991 --cluster 0.7 --clutter 12 --photo-fraction 0.8 --occluders 0.7 --plain-clutter 1.0  # tto_test's
  # the pilot's renders (stop 46): thl's three recipes and seeds on a table plane (0.8) with shadows (0.8)
  T="--table 0.8 --shadows 0.8"
  scene tss 0 --n 3000 --seed 161 $T
  scene tss 1 --n 1500 --seed 173 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5 --distractor-meshes $D/meshes $T
  scene tss 2 --n 1500 --seed 163 --cluster 0.7 $T
  # the same without the shadows (the same scenes: the pilot that showed it is the table), and more of those with
  # fresh seeds, for an 8-object run from ImageNet (train_lite2.sh's CONFIG=lite plan)
  for n in tst:161:173:163 tst2:261:273:263; do IFS=: read -r N A B C2 <<< "$n"
    scene $N 0 --n 3000 --seed $A --table 0.8
    scene $N 1 --n 1500 --seed $B --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5 --distractor-meshes $D/meshes --table 0.8
    scene $N 2 --n 1500 --seed $C2 --cluster 0.7 --table 0.8
  done
else
  for s in 0 1 2; do scene tt9 $s --n 3000 --seed 61; done                                 # tabletop
  scene tt9c 0 --n 2500 --seed 63 --cluster 0.7                                            # targets hiding each other
  for s in 0 1; do scene tl $s --n 1500 --seed 71 --cluster 0.5 --clutter 12 --photo-fraction 0.8; done      # cluttered
  for s in 0 1; do scene tto $s --n 1500 --seed 73 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.5; done
  if [ -n "$MESH" ]; then                                                                  # the detector's mesh renders
    for s in 0 1; do scene tm $s --n 1000 --seed 81 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"; done
    scene tv 0 --n 1000 --seed 85 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"
  fi
  # tv: the shipped detector's --box obj rounds (scene 0 with mesh distractors above, scene 1 with front occluders)
  scene tv 1 --n 1000 --seed 75 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.3
  # tw: the shipped detector's third 448x336 round, the same two recipes with fresh seeds
  [ -n "$MESH" ] && scene tw 0 --n 1000 --seed 87 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes"
  scene tw 1 --n 1000 --seed 77 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.3
  # tcf: tw's two recipes with look-alike distractors (--confusers), fresh seeds
  [ -n "$MESH" ] && scene tcf 0 --n 1000 --seed 89 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes" --confusers 0.5
  scene tcf 1 --n 1000 --seed 79 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --occluders 0.3 --confusers 0.5
  [ -n "$MESH" ] && scene tcf 2 --n 1000 --seed 69 --distractors 10 --cluster 0.5 --clutter 12 --photo-fraction 0.8 --distractor-meshes "$D/meshes" --confusers 1.0
fi
echo "$WHAT renders in $D"
