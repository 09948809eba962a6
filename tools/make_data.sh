#!/usr/bin/env bash
# Data-set plan of data_plan.md: 8 training cities (5 styles x 4 scanners x ALS 4-30 pts/m2, half 'hard'),
# 1 validation city, 2 held-out cities whose town style AND ground scanner are both absent from training,
# then the CS-Campus3D-layout set. All cities in the default CRS (EPSG:32611, UTM metres).
# A second validation city with a solid-state scanner (mid40, another pattern than the held-out livox) gets a
# data set of its own (VA02_DATASET_DIR, default data/ds-va02), so the sets of DATASET_DIR keep their indices.
# Usage: tools/make_data.sh [CITIES_DIR] [DATASET_DIR]   (defaults data/cities/plan1, data/ds-plan1)
set -euo pipefail
CITIES=${1:-data/cities/plan1}
OUT=${2:-data/ds-plan1}
AG=${AGLOC:-.venv/bin/agloc}
mkdir -p "$CITIES"
if [ -n "${WAIT_PID:-}" ]; then while kill -0 "$WAIT_PID" 2>/dev/null; do sleep 5; done; fi
city() {  # name, then agloc synth options
  local name=$1; shift
  if [ -f "$CITIES/$name/ground/poses.csv" ]; then echo "$name: exists"; return; fi
  local t0=$SECONDS
  "$AG" synth "$CITIES/$name" --no-progress "$@"
  echo "$name: $((SECONDS - t0)) s"
}
# training: styles grid/irregular/parks/river/hills/mixed; scanners vlp16/hdl32/os64/van32
city tr01 --seed 101 --size 600 --trajectory-km 1.2 --style grid      --scanner vlp16 --density 14
city tr02 --seed 102 --size 600 --trajectory-km 1.2 --style irregular --scanner hdl32 --density 8  --difficulty hard
city tr03 --seed 103 --size 600 --trajectory-km 1.2 --style mixed     --scanner os64  --density 20 --flight-angle 30
city tr04 --seed 104 --size 600 --trajectory-km 1.2 --style parks     --scanner van32 --density 6  --difficulty hard
city tr05 --seed 105 --size 600 --trajectory-km 1.2 --style river     --scanner vlp16 --density 25 --flight-angle 60
city tr06 --seed 106 --size 600 --trajectory-km 1.2 --style hills     --scanner hdl32 --density 10 --difficulty hard
city tr07 --seed 107 --size 600 --trajectory-km 1.2 --style mixed     --scanner van32 --density 4  --window 10
city tr08 --seed 108 --size 600 --trajectory-km 1.2 --style grid      --scanner os64  --density 30 --difficulty hard --flight-angle 45
# validation (model selection only): a training style/scanner pair not seen together, other seed
city va01 --seed 201 --size 600 --trajectory-km 1.0 --style irregular --scanner os64  --density 12
# held-out: style and scanner both absent from training
city ho_suburban_os128    --seed 301 --size 700 --trajectory-km 1.2 --style suburban   --scanner os128 --density 14
city ho_industrial_livox  --seed 302 --size 700 --trajectory-km 1.2 --style industrial --scanner livox --density 10 --difficulty hard
t0=$SECONDS
"$AG" dataset --train "$CITIES"/tr0? --test "$CITIES"/va01 "$CITIES"/ho_suburban_os128 "$CITIES"/ho_industrial_livox \
  --out "$OUT" --no-negatives --workers 2 --test-trajectories none  # every training walk trains; va01 validates
echo "dataset: $((SECONDS - t0)) s"
# second validation city: solid state (a 38.4 degree cone, not the held-out livox's 70), a training style
city va02 --seed 202 --size 600 --trajectory-km 1.0 --style river --scanner mid40 --density 12
t0=$SECONDS
"$AG" dataset --train "$CITIES"/va01 --test "$CITIES"/va02 --out "${VA02_DATASET_DIR:-data/ds-va02}" --no-negatives \
  --test-trajectories none  # va01 only fills the training slot; set 0 is va02
echo "dataset va02: $((SECONDS - t0)) s"
