#!/usr/bin/env bash
# Ablation sweep by config overrides only (no code changes): one workdir per setting.
#   bash launch/sweep.sh optim.lr 3e-4 1e-3 3e-3
#   bash launch/sweep.sh data.tasks.caption 0 0.25     (weight 0 switches a task off)
# Arms over the rates and the schedule's numbers (optim.lr, muon_lr, warmup_frac, end_lr_frac,
# train.total_steps) run the same compiled programs: with train.compile_cache on, only the first arm compiles.
# Every arm runs the config's fixed train.total_steps; for the same wall time in every arm instead (each
# gets the steps its pace allows): EXTRA="--config.train.time_budget_s=1150 --config.train.total_steps=4800".
set -euo pipefail
cd "$(dirname "$0")/.."
KEY=${1:?usage: launch/sweep.sh CONFIG_KEY VALUE...}
shift
CONFIG=${CONFIG:-configs/tabletop_tiny.py}
for v in "$@"; do
  python -m sinvig_jax.train --config "$CONFIG" --workdir "workdirs/sweep_${KEY//./_}_$v" "--config.$KEY=$v" ${EXTRA:-}
done
