#!/usr/bin/env bash
# Train, export and evaluate the baseline runs one at a time (one core), skipping finished ones
# (a run evaluated after its training is not evaluated again).
# Usage: bash baselines/run_queue.sh DATASET_NAME "algo:seed:budget ..."   (from the repository root)
#   budget: gradient steps, a wall-clock "NNNs" (train_d3rlpy.py --wall-seconds) or CPU seconds "NNNcpu"
#   (--cpu-seconds: equal compute that does not depend on the other jobs; lmap's manifest records cpu_seconds)
#   e.g. bash baselines/run_queue.sh hopper-mod-medium "bc:0:20000 iql:0:30000 cql:0:10000"
#        bash baselines/run_queue.sh currency-random "iql:0:1350s cql:0:1350s"   (runs go to .../iql-s0-1350s)
# Two queues may share items (one per core): a run another queue holds (flock on RUN/.lock) is skipped, and so
# is one the repository holds already (baselines/committed.py: for NNNcpu, having spent >= 90 % of it).
# Runs at the lowest priority (scripts/lowest_priority.sh): its budgets are steps and CPU seconds.
set -euo pipefail
. "$(dirname "$0")/../scripts/lowest_priority.sh"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
. "$(dirname "$0")/../scripts/sgemm_preload.sh"
ds=$1; shift
# Evaluate in the environment the dataset was collected in (its metadata/env_id).
env=$(.venv/bin/python -m lmap_client.collect summary "data/$ds.hdf5" | .venv/bin/python -c "import json,sys; print(json.load(sys.stdin)['env_id'])")
for item in $1; do
  IFS=: read -r algo seed steps <<<"$item"
  name=$algo-s$seed
  budget=(--steps "$steps")
  if [[ $steps == *cpu ]]; then
    name=$name-$steps
    budget=(--cpu-seconds "${steps%cpu}")
  elif [[ $steps == *s ]]; then
    name=$name-$steps
    budget=(--wall-seconds "${steps%s}")
  fi
  run=runs/baselines/$ds/$name
  pol=baselines/policies/$ds
  mkdir -p "$run" "$pol"
  exec 9>"$run/.lock"
  if ! flock -n 9; then
    echo "$(date -u +%T) skip $ds $name: another queue holds it"
    exec 9>&-
    continue
  fi
  # A fresh machine has no runs/: what the repository holds at this budget is not trained again.
  if [ ! -f "$run/train.json" ] && why=$(.venv/bin/python baselines/committed.py "$pol" "$name" "$steps"); then
    echo "$(date -u +%T) $ds $name: $why"
    exec 9>&-
    continue
  fi
  if [ ! -f "$run/train.json" ]; then
    echo "$(date -u +%T) train $ds $name steps=$steps"
    with_lmap_sgemm .venv-baselines/bin/python baselines/train_d3rlpy.py --algo "$algo" --data "data/$ds.hdf5" --seed "$seed" \
      "${budget[@]}" --save-interval 5 --out "$run" > "$run/train.log" 2>&1
  fi
  cp "$run/policy.npz" "$pol/$name.npz"
  cp "$run/train.json" "$pol/$name.train.json"
  if [ -f "runs/baselines/eval/$ds/$name/results.json" ] && [ "runs/baselines/eval/$ds/$name/results.json" -nt "$run/train.json" ]; then
    echo "$(date -u +%T) $ds $name: evaluated already"
    exec 9>&-
    continue
  fi
  echo "$(date -u +%T) eval $ds $name"
  mkdir -p "runs/baselines/eval/$ds"
  .venv/bin/python -m lmap_client.evaluate --env "$env" --episodes 20 --workers 1 --seed 1000 \
    --policy "actor:$pol/$name.npz" --deterministic --no-progress --out "runs/baselines/eval/$ds/$name" \
    > "runs/baselines/eval/$ds-$name.txt" 2>&1 || true
  mv "runs/baselines/eval/$ds-$name.txt" "runs/baselines/eval/$ds/$name.txt"
  cat "runs/baselines/eval/$ds/$name.txt"
  exec 9>&-
done
echo "$(date -u +%T) queue done"
