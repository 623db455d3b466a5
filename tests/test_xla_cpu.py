"""The entry points' XLA:CPU code generation default (sinvig_jax/xla_cpu.py): what it adds to XLA_FLAGS, when."""

from __future__ import annotations

import os

from sinvig_jax import xla_cpu


def test_caps_vector_code_at_avx2_on_x86_only_and_keeps_what_the_user_set():
    f = xla_cpu.flags_with_defaults
    assert f({}, "x86_64") == "--xla_cpu_max_isa=AVX2"
    assert f({"XLA_FLAGS": "--xla_force_host_platform_device_count=8"}, "AMD64") == \
        "--xla_force_host_platform_device_count=8 --xla_cpu_max_isa=AVX2"
    assert f({}, "aarch64") is None  # another architecture: XLA's own choice
    assert f({"XLA_FLAGS": "--xla_cpu_max_isa=AVX512"}, "x86_64") is None  # the user's cap stays
    assert f({"SINVIG_XLA_ISA": "native"}, "x86_64") is None
    assert f({"SINVIG_XLA_ISA": "AVX512"}, "x86_64") == "--xla_cpu_max_isa=AVX512"


def test_apply_defaults_sets_the_process_environment(monkeypatch):
    monkeypatch.setattr(xla_cpu.platform, "machine", lambda: "x86_64")
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    monkeypatch.delenv("SINVIG_XLA_ISA", raising=False)
    xla_cpu.apply_defaults()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=0 --xla_cpu_max_isa=AVX2"
    xla_cpu.apply_defaults()  # once only
    assert os.environ["XLA_FLAGS"].count("xla_cpu_max_isa") == 1
