"""`python -m sinvig_jax.evolve`: self-evolution rounds R0 -> R1 -> ... -> RN in one command.

    python -m sinvig_jax.evolve --config configs/evolve_tabletop.py --workdir workdirs/evolve
    python -m sinvig_jax.evolve --config configs/evolve_tabletop.py --workdir W --config.polish.enabled=False
    python -m sinvig_jax.evolve --config configs/evolve_tabletop.py --workdir W --report   # rebuild the report

Per round: the last round's model plays every role on the unlabeled pool (self-play), the kept games
are polished by an LLM and filtered (polish), mixed with the other data (this round's generated data
config.round.epochs_generated epochs, the rest config.round.epochs_other), the next model is trained
from the last one's weights and evaluated (val / test / HRI bench / cross-validation of roles).
A killed run picks up where it stopped (sinvig_jax/evolve/loop.py); WORKDIR/report.{md,json,png}
hold every round so far.
"""

from __future__ import annotations

import argparse
import logging
import sys

from sinvig_jax import cli, config_lib


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, overrides = config_lib.split_config_args(argv)
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.evolve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="configs/evolve_*.py[:arg]")
    p.add_argument("--workdir", required=True, help="the run's directory (resumed when it holds this run)")
    p.add_argument("--report", action="store_true", help="only rebuild WORKDIR/report.* from what is there")
    p.add_argument("--multihost", action="store_true",
                   help="several hosts share WORKDIR: jax.distributed.initialize() first (see launch/multihost.sh); "
                        "each host plays and polishes its shard, host 0 merges, mixes and evaluates")
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (with --multihost)")
    p.add_argument("--num_processes", type=int, default=None)
    p.add_argument("--process_id", type=int, default=None)
    cli.add_debug_flag(p)
    args = p.parse_args(rest)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    def go() -> int:
        from sinvig_jax.evolve import loop, report

        config = config_lib.load_config(args.config, overrides)
        hosts = loop.ONE_HOST
        if args.multihost:
            import jax

            from sinvig_jax.train import initialize_multihost

            initialize_multihost(args.coordinator, args.num_processes, args.process_id)
            hosts = loop.Hosts(index=jax.process_index(), count=jax.process_count())
        if args.report:
            data = report.write(args.workdir, config)
        else:
            data = loop.evolve(config, args.workdir, hosts=hosts, defaults=config_lib.load_config(args.config))
        if hosts.main:
            with open(f"{args.workdir}/report.md", encoding="utf-8") as f:
                print(f.read())
        return 0 if data["rounds"] or not hosts.main else 1

    return cli.run(go, debug=args.debug)


if __name__ == "__main__":
    from sinvig_jax.malloc import reexec_with_tunables

    reexec_with_tunables()  # once, with glibc settings that keep XLA's freed buffers (malloc.py)
    raise SystemExit(main())
