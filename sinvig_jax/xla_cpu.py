"""XLA:CPU code generation for this project's programs: vector code no wider than AVX2 on x86-64.

XLA's CPU backend compiles each fusion (elementwise work, reductions, normalisation, the optimizer's
updates) for the host's widest vector instructions. On an AVX-512 machine (AMD EPYC, 2 cores) the
tabletop train step ran 9-11% faster with that code capped at AVX2, with the same losses bit for bit
over 200 steps at one batch shape (three A/Bs in one process, BENCHMARKS.md, "Train step"), but a whole
R0 run's losses part from step 50 (the rounding of other shapes' fusions differs; "The main job"
there), so on such a machine the cap's runs and XLA's own choice's differ within a seed's spread.
OFA-tiny's step, whose time is in the matrix products XLA hands to its own kernels, was unchanged. A
machine without AVX-512 gets the same code either way.

`apply_defaults()` adds `--xla_cpu_max_isa=AVX2` to XLA_FLAGS for the process and its children before
JAX starts its backend (it reads XLA_FLAGS once): the entry points' `malloc.reexec_with_tunables()` calls it. It changes
nothing off x86-64, where XLA_FLAGS already names `xla_cpu_max_isa`, or with `SINVIG_XLA_ISA=native`
(XLA's own choice). `SINVIG_XLA_ISA=AVX512` (any XLA ISA name) sets another cap.
"""

from __future__ import annotations

import os
import platform

MAX_ISA = "AVX2"
ENV = "SINVIG_XLA_ISA"
_X86 = ("x86_64", "amd64")


def flags_with_defaults(environ: dict[str, str], machine: str | None = None) -> str | None:
    """The XLA_FLAGS to run with, or None where `environ` needs no change."""
    machine = (machine or platform.machine()).lower()
    want = environ.get(ENV, "").strip() or MAX_ISA
    flags = environ.get("XLA_FLAGS", "")
    if machine not in _X86 or want.lower() == "native" or "xla_cpu_max_isa" in flags:
        return None
    return f"{flags} --xla_cpu_max_isa={want}".strip()


def apply_defaults() -> None:
    """Sets this process's XLA_FLAGS as `flags_with_defaults` says (before JAX's backend starts)."""
    flags = flags_with_defaults(dict(os.environ))
    if flags is not None:
        os.environ["XLA_FLAGS"] = flags
