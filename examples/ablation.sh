#!/usr/bin/env bash
# The paper's ablation: train and evaluate all six rows, then write the table in the paper's format.
#
#   examples/ablation.sh DATA OUT [ENV]
#
# DATA: a preprocessed dataset with an S-BERT embedding (el3dd preprocess --text-encoders sbert[,clip]).
# OUT:  a folder for the runs, the evaluations and table.md.  ENV: desk (default) or calvin.
# Settings (environment variables):
#   LSEG_CKPT    LSeg's demo_e200.ckpt. Unset: a tiny random LSeg, which exercises the pipeline but
#                measures nothing about the paper's claim (no LSeg weights can be downloaded here).
#   PRESET       the recipe: desk-cpu (default: its 60-minute hour per row) or 3dda-calvin
#   STEPS        cap each row at this many training steps; MINUTES a wall-clock budget per row;
#                VAE_STEPS the VAE's steps (default: each the recipe's)
#   CHAINS       evaluation chains per row (default 100; the benchmark is 1000); WORKERS (default 2)
#   EXTRA_EVAL   extra arguments for el3dd evaluate (e.g. "--calvin-config /data/task_D_D/validation")
# Every step resumes: run the script again after an interruption.
set -euo pipefail
DATA=${1:?usage: ablation.sh DATA OUT [ENV]}
OUT=${2:?usage: ablation.sh DATA OUT [ENV]}
ENV=${3:-desk}
PRESET=${PRESET:-desk-cpu}
BUDGET=(); [[ -n "${STEPS:-}" ]] && BUDGET+=(--steps "$STEPS"); [[ -n "${MINUTES:-}" ]] && BUDGET+=(--max-minutes "$MINUTES")
VAE_BUDGET=(); [[ -n "${VAE_STEPS:-}" ]] && VAE_BUDGET+=(--steps "$VAE_STEPS")
CHAINS=${CHAINS:-100}; WORKERS=${WORKERS:-2}; EXTRA_EVAL=${EXTRA_EVAL:-}
if [[ -n "${LSEG_CKPT:-}" ]]; then LSEG=(--backbone-weights "$LSEG_CKPT" --set policy.lseg_size=full)
else LSEG=(--backbone-weights random --set policy.lseg_size=tiny); echo "LSEG_CKPT unset: the lseg rows use a tiny random LSeg"; fi
mkdir -p "$OUT"

train() {  # train NAME ARGS...: train a row, or resume it if it was interrupted
  local name=$1; shift
  if [[ -f "$OUT/$name/final/model.safetensors" ]]; then return; fi
  local resume=(); [[ -f "$OUT/$name/train_config.json" ]] && resume=(--resume)
  el3dd train-ldm "$DATA" --out "$OUT/$name" --preset "$PRESET" ${BUDGET[@]+"${BUDGET[@]}"} ${resume[@]+"${resume[@]}"} "$@"
}

if [[ ! -f "$OUT/vae/final/model.safetensors" ]]; then
  resume=(); [[ -f "$OUT/vae/train_config.json" ]] && resume=(--resume)
  el3dd train-vae "$DATA" --out "$OUT/vae" --preset "$PRESET" ${VAE_BUDGET[@]+"${VAE_BUDGET[@]}"} ${resume[@]+"${resume[@]}"}
fi
train baseline
train sbert --components sbert
train lseg --components lseg "${LSEG[@]}"
train sbert_lseg --components lseg,sbert "${LSEG[@]}"
train ldm --vae "$OUT/vae"
train el3dd --vae "$OUT/vae" --components lseg,sbert "${LSEG[@]}"

for row in baseline sbert lseg sbert_lseg ldm el3dd; do
  # shellcheck disable=SC2086
  el3dd evaluate "$OUT/$row" --env "$ENV" --chains "$CHAINS" --workers "$WORKERS" --out "$OUT/eval/$row" $EXTRA_EVAL
done
python "$(dirname "$0")/ablation_table.py" "$OUT/eval" > "$OUT/table.md"
cat "$OUT/table.md"
