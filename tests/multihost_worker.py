"""One process of tests/test_train.py::test_two_processes_match_one_device (run as a script).

  python tests/multihost_worker.py COORDINATOR NUM_PROCESSES PROCESS_ID

Joins the cluster through train.initialize_multihost (gloo collectives on CPU), trains the test's tiny
model for 3 steps data-parallel over every process's devices, each process feeding its own rows of the
synthetic global batches (jax.make_array_from_process_local_data, as the trainer does), and prints the
losses as one JSON line.
"""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    coordinator, n, pid = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    from sinvig_jax import train

    train.initialize_multihost(coordinator, n, pid)
    import jax
    import numpy as np

    from sinvig_jax import optim
    from sinvig_jax.models import build_model
    from tests.test_train import synthetic_batches, tiny_config

    config = tiny_config(data=-1, fsdp=1)
    mesh = train.make_mesh(config.mesh)
    model = build_model(config.model)
    tx, schedule = optim.make_optimizer(config.optim, config.train.total_steps)
    init_fn = lambda r: train.init_state(model, tx, config, r)  # noqa: E731
    shardings = train.state_shardings(jax.eval_shape(init_fn, jax.random.key(0)), mesh)
    state = jax.jit(init_fn, out_shardings=shardings)(jax.random.key(0))
    bsh = train.batch_sharding(mesh)
    step = jax.jit(train.make_train_step(model, tx, schedule, config), in_shardings=(shardings, bsh),
                   out_shardings=(shardings, None), donate_argnums=0)
    losses = []
    for b in synthetic_batches(3):
        rows = len(b["image"]) // n
        local = {k: v[pid * rows:(pid + 1) * rows] for k, v in b.items()}
        state, m = step(state, {k: jax.make_array_from_process_local_data(bsh, v) for k, v in local.items()})
        losses.append(float(m["loss"]))
    print(json.dumps({"process": jax.process_index(), "processes": jax.process_count(),
                      "devices": jax.device_count(), "losses": losses,
                      "finite": bool(np.isfinite(losses).all())}), flush=True)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main()
