"""The entry points' glibc malloc settings (sinvig_jax/malloc.py): what re-execution adds, and its effect."""

from __future__ import annotations

import ctypes
import json
import os
import platform
import subprocess
import sys

import pytest

from sinvig_jax import malloc

PROBE = r'''
import ctypes, json, os, sys, threading
sys.path.insert(0, {root!r})
from sinvig_jax.malloc import reexec_with_tunables
reexec_with_tunables()
import numpy as np

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
out = {{}}

def work():  # as XLA's buffers: a large allocation on a thread other than the main one
    buf = np.ones(64 << 20, np.uint8)
    out["mmapped_bytes"] = libc.mallinfo2().hblkhd
    del buf

t = threading.Thread(target=work)
t.start()
t.join()
print(json.dumps({{"tunables": os.environ.get("GLIBC_TUNABLES", ""), "argv": sys.argv[1:], **out}}))
'''


def test_tunables_env_adds_what_is_missing_and_keeps_what_is_given():
    env = malloc.tunables_env({"PATH": "/bin"})
    assert env["GLIBC_TUNABLES"] == ":".join(malloc.TUNABLES) and env["PATH"] == "/bin"
    # a user's own value of one setting wins; other tunables they set are kept
    env = malloc.tunables_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=4:glibc.malloc.tcache_count=0"})
    assert env["GLIBC_TUNABLES"].split(":") == ["glibc.malloc.arena_max=4", "glibc.malloc.tcache_count=0",
                                                *malloc.TUNABLES[1:]]
    assert malloc.tunables_env({"GLIBC_TUNABLES": ":".join(malloc.TUNABLES)}) is None
    assert malloc.tunables_env({malloc.OPT_OUT: "1"}) is None
    assert malloc.tunables_env({malloc.OPT_OUT: "0"}) is not None
    # the re-executed process never re-executes again, even if glibc ignored the settings
    assert malloc.tunables_env(env) is None


@pytest.mark.skipif(sys.platform != "linux" or platform.libc_ver()[0] != "glibc"
                    or not hasattr(ctypes.CDLL(None), "mallinfo2"), reason="glibc >= 2.33 only")
def test_reexecuted_command_keeps_large_thread_buffers_off_mmap(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = tmp_path / "probe.py"
    script.write_text(PROBE.format(root=root))
    clean = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", malloc.OPT_OUT, malloc._MARK)}

    def run(**extra):
        r = subprocess.run([sys.executable, str(script), "--flag", "x y"], env={**clean, **extra},
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.strip().splitlines()[-1])

    tuned = run()
    assert tuned["tunables"] == ":".join(malloc.TUNABLES)
    assert tuned["argv"] == ["--flag", "x y"]  # the same command line, re-executed
    assert tuned["mmapped_bytes"] == 0  # served from the shared heap, reused by the next allocation
    system = run(**{malloc.OPT_OUT: "1"})
    assert system["tunables"] == "" and system["mmapped_bytes"] >= 64 << 20
