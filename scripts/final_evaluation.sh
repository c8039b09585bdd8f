#!/usr/bin/env bash
# The final evaluation (docs/experiments/final-evaluation.md): renders the final evaluation set
# once, after the commit that freezes every choice, and measures every headline figure on it.
#   bash scripts/final_evaluation.sh CDIT_CHECKPOINT ACDIT_CHECKPOINT [OUT=runs/final]
# Refuses to run on a working tree with uncommitted changes (the frozen commit is recorded) or
# when OUT already holds a rendered set (the set is rendered once). Resumable: every finished
# step leaves its folder, and a step whose folder holds results.json is skipped on a re-run.
set -euo pipefail
CDIT=${1:?the base CDiT checkpoint, NWM rows}
ACDIT=${2:?the DR-NWM AC-DiT checkpoint}
OUT=${3:-runs/final}
DATA=$OUT/data
if [ -n "$(git status --porcelain --untracked-files=no)" ]; then
  echo "error: uncommitted changes: commit the choices first (the final set is rendered after the freeze)" >&2
  exit 2
fi
mkdir -p "$OUT"
if [ ! -f "$OUT/FROZEN_COMMIT" ]; then
  [ -e "$DATA" ] && { echo "error: $DATA exists without $OUT/FROZEN_COMMIT: not a set this script rendered" >&2; exit 2; }
  git rev-parse HEAD > "$OUT/FROZEN_COMMIT"
  # the models' world (world seed 0, arcs), trajectory seed 9001: used by nothing else in the package
  drnwm world generate --out "$DATA" --trajectories 64 --frames 72 --size 64 --seed 9001 --world-seed 0 \
      --test-fraction 0.99 --val-fraction 0 --profile arcs
fi
echo "final evaluation at the frozen commit $(cat "$OUT/FROZEN_COMMIT") (now at $(git rev-parse HEAD))"

run() {  # NAME ARGS...: one eval run unless already done
  local name=$1; shift
  [ -f "$OUT/$name/results.json" ] && { echo "done: $name"; return; }
  drnwm eval --data "$DATA" --protocol rollout --horizons 1,2,4,8,16 --cases 50 "$@" --out "$OUT/$name"
}
for s in 0 1 2; do
  run nwm-4fps-s$s --checkpoint "$CDIT" --mode ar --step 1 --steps 10 --seeds $s --name "NWM AR (4 fps)"
  run nwm-1fps-s$s --checkpoint "$CDIT" --mode ar --step 4 --steps 10 --seeds $s --name "NWM AR (1 fps)"
  run drnwm-s$s --checkpoint "$ACDIT" --mode anchor --steps 10 --seeds $s --name "DR-NWM"
done
for row in nwm-4fps nwm-1fps drnwm; do
  [ -f "$OUT/$row/results.json" ] || drnwm eval merge "$OUT/$row-s0" "$OUT/$row-s1" "$OUT/$row-s2" --out "$OUT/$row"
done
# Tables 1 and 2 (robust geometric protocol), DR-NWM against each NWM baseline
drnwm eval compare "$OUT/nwm-4fps" "$OUT/drnwm" --out "$OUT/report-vs-4fps"
drnwm eval compare "$OUT/nwm-1fps" "$OUT/drnwm" --out "$OUT/report-vs-1fps"
# Sampler sensitivity at 16 s: DDIM 50 on the 50 cases, DDPM 250 on 10
for spec in "ddim 50 50" "ddpm 250 10"; do
  set -- $spec
  run nwm-4fps-$1$2 --checkpoint "$CDIT" --mode ar --step 1 --sampler $1 --steps $2 --cases $3 --seeds 0 --horizons 16 --no-fid
  run nwm-1fps-$1$2 --checkpoint "$CDIT" --mode ar --step 4 --sampler $1 --steps $2 --cases $3 --seeds 0 --horizons 16 --no-fid
  run drnwm-$1$2 --checkpoint "$ACDIT" --mode anchor --sampler $1 --steps $2 --cases $3 --seeds 0 --horizons 16 --no-fid
done
# Table 4 at the paper's 4 s goal: NWM's CEM budget on 10 cases, the affordable one on 40
for who in "nwm-4fps $CDIT ar 1" "nwm-1fps $CDIT ar 4" "drnwm $ACDIT anchor 1"; do
  set -- $who
  [ -d "$OUT/plan-nwm-budget-$1" ] || drnwm plan --data "$DATA" --checkpoint "$2" --mode "$3" --step "$4" \
      --preset nwm --iterations 1 --horizon 4s --cases 10 --out "$OUT/plan-nwm-budget-$1"
  [ -d "$OUT/plan-paper-$1" ] || drnwm plan --data "$DATA" --checkpoint "$2" --mode "$3" --step "$4" \
      --preset paper --horizon 4s --cases 40 --out "$OUT/plan-paper-$1"
done
echo "final evaluation written to $OUT (frozen commit $(cat "$OUT/FROZEN_COMMIT"))"
