#!/usr/bin/env bash
# Issue 14 item 5: the patch-level SSL term vs none, 3 seeds per arm, everything else equal, then
# evaluation of every run on the plan's validation and held-out sets and the large held-out town.
#
#   tools/ssl_ablation.sh INIT.safetensors     # the previous shipped small (git show 12d5133:model/weights/small.*)
#   .venv/bin/python tools/ssl_ablation_summary.py [--card]     # mean ± sd per set; --card writes it into model/weights/small.json
#
# Needs data/ds-plan1-train, data/ds-plan1 (tools/make_data.sh) and data/ds-large. Two runs at a time, one
# thread each (about 25 min for an SSL run and 10 min without on the 2 cores). Runs go to runs/ssl-ablation/.
set -u
cd "$(dirname "$0")/.."
INIT=${1:?usage: tools/ssl_ablation.sh INIT.safetensors (with its .json card beside it)}
A=runs/ssl-ablation
mkdir -p $A

job() {  # arm seed: train (unless done), then evaluate
  local arm=$1 s=$2 r=$A/$1-s$2 flag=""
  [ "$arm" = nossl ] && flag=--no-ssl
  if [ ! -f $r/final.safetensors ]; then
    OMP_NUM_THREADS=1 .venv/bin/agloc train data/ds-plan1-train --out $r --config small --init "$INIT" $flag \
      --hard-negatives 4 --lr 3e-4 --batch-queries 8 --epochs 4 --steps-per-epoch 225 --seed $s --threads 1 \
      --no-progress $([ -f $r/checkpoint.pt ] && echo --resume) > $r.log 2>&1 || { echo "train $arm s$s failed"; return 1; }
  fi
  for k in 0 1 2; do
    OMP_NUM_THREADS=1 .venv/bin/agloc eval $r/final.safetensors --data data/ds-plan1 --eval-set $k --er-k 10 \
      --no-baselines --no-handcrafted --threads 1 --out $r/eval-set$k > $r/eval-set$k.log 2>&1
  done
  OMP_NUM_THREADS=1 .venv/bin/agloc eval $r/final.safetensors --data data/ds-large --eval-set 0 --er-k 10 \
    --no-baselines --no-handcrafted --threads 1 --out $r/eval-large > $r/eval-large.log 2>&1
  echo "$arm s$s done $(date +%T)"
}
export -f job
export A INIT
printf "nossl 0\nssl 0\nnossl 1\nssl 1\nnossl 2\nssl 2\n" | xargs -P 2 -L 1 bash -c 'job "$0" "$1"'
