#!/usr/bin/env bash
# Train SAC behaviour policies one after another (one core), each resumable: a rerun of the same
# queue continues every run where its last checkpoint stopped and skips finished ones. Runs at
# nice 19 so that builds and tests on the same machine keep their speed.
# Usage (from the repository root, after `make setup-train`):
#   bash scripts/sac_queue.sh "ENV_ID:RUN_NAME:STEPS[:medium] ..."
#   e.g. bash scripts/sac_queue.sh "lmap/Walker2dModNoise-v0:sac-walker2d-mod-s0:500000"
# ":medium" stops the run earlier, once its saved replay buffer holds its medium checkpoint (what a
# medium-replay dataset needs; `collect train-sac --until-medium`); the same item without it goes on to STEPS.
# Run directories go to runs/RUN_NAME (model, replay buffer, actors, progress.jsonl); copy the
# actors and progress.jsonl into client-py/policies/RUN_NAME to commit them, and model.zip into
# client-py/policies/RUN_NAME/resume/ so that a new machine resumes the run (without the replay
# buffer, which is too large to commit: sac.py refills it with the current policy).
set -euo pipefail
. "$(dirname "$0")/lowest_priority.sh"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
. "$(dirname "$0")/sgemm_preload.sh"
[ $# -eq 1 ] || { echo "usage: $0 \"ENV_ID:RUN_NAME:STEPS ...\"" >&2; exit 2; }
for item in $1; do
  IFS=: read -r env name steps until <<<"$item"
  [ -n "$env" ] && [ -n "$name" ] && [ -n "$steps" ] && [[ "${until:-}" =~ ^(medium)?$ ]] ||
    { echo "bad queue item '$item' (ENV_ID:RUN_NAME:STEPS or ENV_ID:RUN_NAME:STEPS:medium)" >&2; exit 2; }
  stop=()
  [ -n "${until:-}" ] && stop=(--until-medium)
  echo "$(date -u +%T) sac $env -> runs/$name (to $steps steps${until:+ or its medium checkpoint})"
  # A new machine has no runs/: start from the committed resume point, if there is one.
  committed=client-py/policies/$name
  if [ ! -f "runs/$name/model.zip" ] && [ -f "$committed/resume/model.zip" ]; then
    mkdir -p "runs/$name/actors"
    cp "$committed/resume/model.zip" "runs/$name/model.zip"
    cp "$committed"/actors/*.npz "runs/$name/actors/" 2>/dev/null || true
    [ -f "$committed/progress.jsonl" ] && cp "$committed/progress.jsonl" "runs/$name/"
    [ -f "$committed/config.json" ] && cp "$committed/config.json" "runs/$name/"
    echo "$(date -u +%T) resuming $name from $committed/resume/model.zip"
  fi
  with_lmap_sgemm .venv/bin/python -m lmap_client.collect train-sac --env "$env" --run-dir "runs/$name" \
    --steps "$steps" --seed 0 "${stop[@]}"
done
echo "$(date -u +%T) queue done"
