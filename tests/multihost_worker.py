"""One process of tests/test_train.py::test_two_processes_match_one_device (run as a script).

  python tests/multihost_worker.py COORDINATOR NUM_PROCESSES PROCESS_ID

Joins the cluster through train.initialize_multihost (gloo collectives on CPU), trains the test's tiny
model for 3 steps data-parallel over every process's devices (test_train.run_steps: each process feeds
its own rows of the synthetic global batches through jax.make_array_from_process_local_data, as the
trainer does), and prints the losses and `train_budget.process0_value` of a per-process number as one JSON line.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    coordinator, n, pid = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    from sinvig_jax import train, train_budget

    train.initialize_multihost(coordinator, n, pid)
    import jax
    import numpy as np

    from tests.test_train import run_steps, tiny_config

    losses, _ = run_steps(tiny_config(data=-1, fsdp=1))
    agreed = train_budget.process0_value(100 + pid)  # the time budget's run length: process 0's everywhere
    print(json.dumps({"process": jax.process_index(), "processes": jax.process_count(),
                      "devices": jax.device_count(), "losses": losses, "agreed": agreed,
                      "finite": bool(np.isfinite(losses).all())}), flush=True)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
