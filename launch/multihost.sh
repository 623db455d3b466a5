#!/usr/bin/env bash
# Multi-host training: run this same command on every host (one process per host; each process sees
# its local accelerators). jax.distributed.initialize() reads the cluster from the environment on
# Cloud TPU / SLURM / Open MPI; elsewhere pass the coordinator explicitly:
#
#   COORDINATOR=10.0.0.1:1234 NUM_PROCESSES=4 PROCESS_ID=$i bash launch/multihost.sh WORKDIR [overrides]
#
# Every host feeds its own slice of the global batch (config.data.batch_size / process count) from its
# own shard of the records; the workdir must be shared storage (checkpoints are written collectively).
# CPU-only hosts work too: the trainer sets gloo as the CPU collectives (train.initialize_multihost;
# tests/test_train.py::test_two_processes_match_one_device runs two processes on one machine).
# Length-bucketed batches (data.bucket_window > 0) still need one process: pass
# --config.data.bucket_window=0 for a multi-process run of the tabletop configs.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:?usage: launch/multihost.sh WORKDIR [--config.k=v ...]}
shift
CONFIG=${CONFIG:-configs/sinvig_huge.py}
args=(--config "$CONFIG" --workdir "$WORK" --multihost)
[ -n "${COORDINATOR:-}" ] && args+=(--coordinator "$COORDINATOR" --num_processes "$NUM_PROCESSES" --process_id "$PROCESS_ID")
exec python -m sinvig_jax.train "${args[@]}" "$@"
