#!/usr/bin/env bash
# Train SAC behaviour policies one after another (one core), each resumable: a rerun of the same
# queue continues every run where its last checkpoint stopped and skips finished ones. Runs at
# nice 19 so that builds and tests on the same machine keep their speed.
# Usage (from the repository root, after `make setup-train`):
#   bash scripts/sac_queue.sh "ENV_ID:RUN_NAME:STEPS ..."
#   e.g. bash scripts/sac_queue.sh "lmap/Walker2dModNoise-v0:sac-walker2d-mod-s0:500000"
# Run directories go to runs/RUN_NAME (model, replay buffer, actors, progress.jsonl); copy the
# actors and progress.jsonl into client-py/policies/RUN_NAME to commit them.
set -euo pipefail
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
[ $# -eq 1 ] || { echo "usage: $0 \"ENV_ID:RUN_NAME:STEPS ...\"" >&2; exit 2; }
for item in $1; do
  IFS=: read -r env name steps <<<"$item"
  [ -n "$env" ] && [ -n "$name" ] && [ -n "$steps" ] || { echo "bad queue item '$item'" >&2; exit 2; }
  echo "$(date -u +%T) sac $env -> runs/$name (to $steps steps)"
  nice -n 19 .venv/bin/python -m lmap_client.collect train-sac --env "$env" --run-dir "runs/$name" \
    --steps "$steps" --seed 0
done
echo "$(date -u +%T) queue done"
