#!/usr/bin/env bash
# The paper's ablation at several training seeds: train and evaluate every row, then write the table in the
# paper's format with 95 % intervals over the seeds and a paired test per component.
#
#   examples/ablation.sh DATA OUT [ENV]
#   STEPS=15000 examples/ablation.sh data/desk-h5 runs/ablation      # the desk, 15000 steps per row
#
# DATA: a preprocessed dataset with an S-BERT embedding (el3dd preprocess --text-encoders sbert[,clip]; the
#       paper's all-mpnet-base-v2 offline: --sbert-model mpnet). ENV: desk (default) or calvin.
# OUT:  OUT/seedS/vae, OUT/seedS/ROW (the runs), OUT/eval/seedS/ROW (their evaluations), OUT/table.md and
#       OUT/table.json (examples/ablation_table.py), rewritten after every evaluation from what is measured.
# Rows: baseline (3DDA: action diffusion), sbert (--components sbert), ldm (--vae: latent diffusion) and
#       ldm_sbert (both: EL3DD without LSeg). With LSEG_CKPT also lseg, sbert_lseg and el3dd (all three);
#       without it the table lists those rows as not measured: no LSeg weights can be downloaded, and a
#       random LSeg would measure nothing about the paper's claim.
# Settings (environment variables):
#   SEEDS        training seeds (default "0 1 2"): each trains its own VAE and rows with --seed S
#   LSEG_CKPT    LSeg's demo_e200.ckpt: also train the LSeg rows (--backbone-weights, policy.lseg_size=full)
#   PRESET       the recipe: desk-cpu (default) or 3dda-calvin
#   STEPS        exactly this many training steps per row, with no wall-clock stop (--set max_minutes=null)
#   MINUTES      a wall-clock budget per row instead (--max-minutes; with STEPS, whichever comes first).
#                Neither: the recipe's own (desk-cpu: an hour's clock). VAE_STEPS: the VAE's steps (default
#                the recipe's)
#   CHAINS       evaluation chains per row (default 100; the benchmark is 1000); WORKERS (default 2)
#   EXTRA_TRAIN  extra arguments for every row's el3dd train-ldm (e.g. "--set text_embedding=NAME")
#   EXTRA_EVAL   extra arguments for el3dd evaluate (e.g. "--calvin-config /data/task_D_D/validation")
# Why a fixed step count (STEPS) is the fair comparison: under a clock, a row's budget in steps depends on
# whatever else the machine runs meanwhile and on the row's own cost per step (latent diffusion, S-BERT and
# LSeg differ), so two rows would differ in how long they were optimised as well as in their component.
# With STEPS every row, at every seed, gets the same optimisation (the same steps, batches and learning-rate
# curve) however busy or noisy the machine is; only the wall-clock time differs, which the table does not
# compare. 15000 steps is about what the desk-cpu recipe's hour reaches on a fast 2-core CPU (the CPUs
# measured reached 10000 to 18000 steps in it).
# Every row at every seed is evaluated with el3dd evaluate's defaults: the same first CHAINS protocol
# chains, CALVIN's validation sentences and evaluation seed 0, so rows pair chain by chain.
# Every stage resumes: run the script again after an interruption (an evaluation that finished is kept; to
# change CHAINS use another OUT).
set -euo pipefail
DATA=${1:?usage: ablation.sh DATA OUT [ENV]}
OUT=${2:?usage: ablation.sh DATA OUT [ENV]}
ENV=${3:-desk}
HERE=$(cd "$(dirname "$0")" && pwd)
PRESET=${PRESET:-desk-cpu}
SEEDS=${SEEDS:-0 1 2}
CHAINS=${CHAINS:-100}; WORKERS=${WORKERS:-2}; EXTRA_TRAIN=${EXTRA_TRAIN:-}; EXTRA_EVAL=${EXTRA_EVAL:-}
BUDGET=()
if [[ -n "${MINUTES:-}" ]]; then
  BUDGET+=(--max-minutes "$MINUTES"); [[ -n "${STEPS:-}" ]] && BUDGET+=(--steps "$STEPS")
elif [[ -n "${STEPS:-}" ]]; then
  BUDGET+=(--steps "$STEPS" --set max_minutes=null)
fi
VAE_BUDGET=(); [[ -n "${VAE_STEPS:-}" ]] && VAE_BUDGET+=(--steps "$VAE_STEPS")
ROWS=(baseline sbert ldm ldm_sbert); LSEG=()
if [[ -n "${LSEG_CKPT:-}" ]]; then
  [[ -f "$LSEG_CKPT" ]] || { echo "LSEG_CKPT=$LSEG_CKPT: no such file" >&2; exit 2; }
  LSEG=(--backbone-weights "$LSEG_CKPT" --set policy.lseg_size=full)
  ROWS=(baseline sbert lseg sbert_lseg ldm ldm_sbert el3dd)
else
  echo "LSEG_CKPT unset: the LSeg rows (lseg, sbert_lseg, el3dd) are not trained; the table lists them as not measured"
fi
mkdir -p "$OUT"

RESUME=()
resume_flag() {  # resume_flag RUN: RESUME=(--resume) for a run that has started, after clearing one with nothing to resume
  local run=$1
  if [[ -f "$run/train_config.json" && ! -f "$run/checkpoints/latest" ]]; then
    echo "$run: started but stopped before its first checkpoint; starting it again" >&2
    rm -rf "$run"
  fi
  RESUME=(); [[ -f "$run/train_config.json" ]] && RESUME=(--resume)
  return 0
}

ARGS=()
row_args() {  # row_args ROW SEED: ARGS=(the row's components)
  local vae="$OUT/seed$2/vae"
  case $1 in
    baseline) ARGS=() ;;
    sbert) ARGS=(--components sbert) ;;
    lseg) ARGS=(--components lseg "${LSEG[@]}") ;;
    sbert_lseg) ARGS=(--components lseg,sbert "${LSEG[@]}") ;;
    ldm) ARGS=(--vae "$vae") ;;
    ldm_sbert) ARGS=(--vae "$vae" --components sbert) ;;
    el3dd) ARGS=(--vae "$vae" --components lseg,sbert "${LSEG[@]}") ;;
  esac
}

for seed in $SEEDS; do
  vae="$OUT/seed$seed/vae"
  if [[ ! -f "$vae/final/model.safetensors" ]]; then
    resume_flag "$vae"
    el3dd train-vae "$DATA" --out "$vae" --preset "$PRESET" --seed "$seed" ${VAE_BUDGET[@]+"${VAE_BUDGET[@]}"} ${RESUME[@]+"${RESUME[@]}"}
  fi
  for row in "${ROWS[@]}"; do
    run="$OUT/seed$seed/$row"
    if [[ ! -f "$run/final/model.safetensors" ]]; then
      resume_flag "$run"
      row_args "$row" "$seed"
      # shellcheck disable=SC2086
      el3dd train-ldm "$DATA" --out "$run" --preset "$PRESET" --seed "$seed" ${ARGS[@]+"${ARGS[@]}"} \
        ${BUDGET[@]+"${BUDGET[@]}"} $EXTRA_TRAIN ${RESUME[@]+"${RESUME[@]}"}
    fi
    ev="$OUT/eval/seed$seed/$row"
    if [[ ! -f "$ev/results.json" ]]; then  # an unfinished evaluation resumes its remaining chains
      # shellcheck disable=SC2086
      el3dd evaluate "$run" --env "$ENV" --chains "$CHAINS" --workers "$WORKERS" --out "$ev" $EXTRA_EVAL
    fi
    python "$HERE/ablation_table.py" "$OUT" > /dev/null
  done
done
cat "$OUT/table.md"
