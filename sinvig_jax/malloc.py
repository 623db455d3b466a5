"""glibc malloc settings for JAX's CPU programs: keep freed buffers in the process instead of unmapping them.

XLA's CPU runtime allocates each program run's buffers afresh (temporaries of a train step total
tens of MB). JAX runs programs on its own threads, and glibc serves a large request from a non-main
thread with a fresh `mmap` (a thread arena's heap cannot hold it) and frees it with `munmap`, so
every step faults all of its pages in again, zeroed by the kernel: about a fifth of an R0 run's CPU
time on the tabletop world was system time (BENCHMARKS.md). With one arena (`arena_max=1`), no
mmap-served chunks (`mmap_max=0`) and no trimming of the heap's top, freed buffers stay in the heap
and the next step reuses them: the train step's page faults drop about five-fold. One arena alone
changes nothing, nor do the other two without it: a thread arena serves a request its heap cannot
hold from mmap whatever `mmap_max` says.

`GLIBC_TUNABLES` is read once, when the process starts, so a command line entry point calls
`reexec_with_tunables()` first: it re-executes the same command once with the settings added to the
environment (child processes, e.g. grain's workers, inherit them). `SINVIG_SYSTEM_MALLOC=1` keeps the
system's settings; settings the user already gave in `GLIBC_TUNABLES` are kept as they are.
"""

from __future__ import annotations

import os
import platform
import sys

TUNABLES = (
    "glibc.malloc.arena_max=1",
    "glibc.malloc.mmap_max=0",
    "glibc.malloc.trim_threshold=17179869184",  # 16 GiB: never give the heap's top back
)
OPT_OUT = "SINVIG_SYSTEM_MALLOC"
_MARK = "SINVIG_MALLOC_REEXEC"  # set in the re-executed process: never re-execute twice


def tunables_env(environ: dict[str, str]) -> dict[str, str] | None:
    """The environment to re-execute with, or None if `environ` needs no change (opted out, already
    re-executed, or every setting already named in its GLIBC_TUNABLES)."""
    if environ.get(OPT_OUT, "") not in ("", "0") or environ.get(_MARK):
        return None
    given = environ.get("GLIBC_TUNABLES", "")
    names = {t.split("=", 1)[0] for t in given.split(":") if t}
    missing = [t for t in TUNABLES if t.split("=", 1)[0] not in names]
    if not missing:
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join([*filter(None, [given]), *missing]), _MARK: "1"}


def reexec_with_tunables() -> None:
    """Re-execute this Python command with `TUNABLES` in GLIBC_TUNABLES (Linux with glibc only).

    Call it first thing in a command line entry point's `if __name__ == "__main__":`, never from
    library code: the process is replaced (same interpreter, same arguments), so nothing done before
    the call survives. Does nothing if there is nothing to add, or where the original command line is
    unknown (`sys.orig_argv`, Python >= 3.10). First it sets the process's XLA:CPU defaults
    (`xla_cpu.apply_defaults`: AVX2-wide vector code on x86-64), which the re-executed process inherits.
    """
    from sinvig_jax import xla_cpu

    xla_cpu.apply_defaults()
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc" or not getattr(sys, "orig_argv", None):
        return
    env = tunables_env(dict(os.environ))
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
