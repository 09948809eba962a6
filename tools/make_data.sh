#!/usr/bin/env bash
# Data-set plan of data_plan.md. Plan 1: 8 training cities (5 styles x 4 scanners x ALS 4-30 pts/m2, half 'hard'),
# 1 validation city, 2 held-out cities whose town style AND ground scanner are both absent from training,
# then the CS-Campus3D-layout set, in the default CRS (EPSG:32611, UTM metres). Plan 2 (data/ds-plan2, what the
# polar of plan 2 trained on): 8 more training cities, one of them in US feet, and the same evaluation sets. Plan 3
# (data/ds-plan3): 8 more, three of them with a solid-state scanner of their own (horizon), the same evaluation sets.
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
dataset() {  # output folder, then agloc dataset options; a finished set (build.json) is kept
  local out=$1; shift
  if [ -f "$out/build.json" ]; then echo "$out: exists"; return; fi
  local t0=$SECONDS
  "$AG" dataset --out "$out" --no-negatives --workers 2 --test-trajectories none "$@"  # every training walk trains
  echo "$out: $((SECONDS - t0)) s"
}
dataset "$OUT" --train "$CITIES"/tr0? --test "$CITIES"/va01 "$CITIES"/ho_suburban_os128 "$CITIES"/ho_industrial_livox
# second validation city: solid state (a 38.4 degree cone, not the held-out livox's 70), a training style
city va02 --seed 202 --size 600 --trajectory-km 1.0 --style river --scanner mid40 --density 12
dataset "${VA02_DATASET_DIR:-data/ds-va02}" --train "$CITIES"/va01 --test "$CITIES"/va02  # set 0 is va02
# eight more training cities: the same styles and scanners, other seeds, mounting heights, ranges, accumulation
# windows, ALS densities, flight headings and overlaps, and one city in US feet
city tr09 --seed 109 --size 600 --trajectory-km 1.2 --style irregular --scanner vlp16 --density 18 --sensor-height 1.8 --window 5
city tr10 --seed 110 --size 600 --trajectory-km 1.2 --style hills     --scanner os64  --density 6  --flight-angle 15 --max-range 80
city tr11 --seed 111 --size 600 --trajectory-km 1.2 --style river     --scanner hdl32 --density 22 --difficulty hard --window 0
city tr12 --seed 112 --size 600 --trajectory-km 1.2 --style parks     --scanner vlp16 --density 12 --sensor-height 2.6 --flight-angle 75
city tr13 --seed 113 --size 600 --trajectory-km 1.2 --style grid      --scanner van32 --density 16 --overlap 0.6 --difficulty hard
city tr14 --seed 114 --size 600 --trajectory-km 1.2 --style mixed     --scanner hdl32 --density 5  --window 20 \
  --crs '+proj=tmerc +lon_0=-117 +k=0.9996 +x_0=1640416.6667 +units=us-ft'
city tr15 --seed 115 --size 600 --trajectory-km 1.2 --style irregular --scanner os64  --density 9  --difficulty hard --window 15
city tr16 --seed 116 --size 600 --trajectory-km 1.2 --style hills     --scanner vlp16 --density 28 --max-range 70 --flight-angle 90
# all sixteen training cities; its evaluation sets are ds-plan1's (0 va01, 1 suburban, 2 livox), the same builds
dataset "${PLAN2_DATASET_DIR:-data/ds-plan2}" --train "$CITIES"/tr0? "$CITIES"/tr1[0-6] \
  --test "$CITIES"/va01 "$CITIES"/ho_suburban_os128 "$CITIES"/ho_industrial_livox
# plan 3: eight more training cities (tr17-tr24); three carry a solid-state scanner of their own (horizon, an
# 81.7 x 25.1 degree field: neither the held-out livox nor the validation mid40)
city tr17 --seed 117 --size 600 --trajectory-km 1.2 --style grid      --scanner horizon --density 10 --window 10
city tr18 --seed 118 --size 600 --trajectory-km 1.2 --style hills     --scanner horizon --density 20 --difficulty hard --window 20
city tr19 --seed 119 --size 600 --trajectory-km 1.2 --style irregular --scanner van32   --density 7  --difficulty hard --flight-angle 20
city tr20 --seed 120 --size 600 --trajectory-km 1.2 --style parks     --scanner os64    --density 24 --window 0 --sensor-height 1.7
city tr21 --seed 121 --size 600 --trajectory-km 1.2 --style river     --scanner hdl32   --density 13 --overlap 0.5 --max-range 90
city tr22 --seed 122 --size 600 --trajectory-km 1.2 --style mixed     --scanner vlp16   --density 9  --difficulty hard --flight-angle 70
city tr23 --seed 123 --size 600 --trajectory-km 1.2 --style grid      --scanner hdl32   --density 26 --window 15
city tr24 --seed 124 --size 600 --trajectory-km 1.2 --style irregular --scanner horizon --density 16 --window 5 --difficulty hard
# all twenty-four training cities, the same evaluation sets in the same order
dataset "${PLAN3_DATASET_DIR:-data/ds-plan3}" --train "$CITIES"/tr0? "$CITIES"/tr1? "$CITIES"/tr2[0-4] \
  --test "$CITIES"/va01 "$CITIES"/ho_suburban_os128 "$CITIES"/ho_industrial_livox
# held-out C (tenth use): suburban + livox, both absent from training, as a second solid-state town; a data set of
# its own (SLIVOX_DATASET_DIR, default data/ds-slivox; set 0; va01 only fills the data set's training side)
city ho_suburban_livox --seed 303 --size 700 --trajectory-km 1.2 --style suburban --scanner livox --density 12
dataset "${SLIVOX_DATASET_DIR:-data/ds-slivox}" --train "$CITIES"/va01 --test "$CITIES"/ho_suburban_livox
