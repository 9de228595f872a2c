"""``mmsf.utils.memory.keep_freed_memory``: freed blocks stay in the process and are reused."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import json, os
    import numpy as np
    from mmsf.utils.memory import keep_freed_memory
    kept = keep_freed_memory()
    def rss():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    def touch():  # a fresh 64 MiB block (above glibc's largest dynamic mmap threshold), written in full
        a = np.empty(64 << 20, np.uint8)
        a[:] = 1
        del a
    start = rss()
    touch()
    retained = rss() - start  # what the freed block left in the process
    touch()
    again = rss() - start  # the second block reused it (kept) or was mapped and unmapped again
    print(json.dumps({"kept": kept, "retained": retained, "again": again}))
""")


def _probe(value: str) -> dict:
    import json

    env = {**os.environ, "MMSF_KEEP_FREED_MEMORY": value}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning is Linux-only")
def test_freed_blocks_are_reused_and_the_switch_turns_it_off():
    kept, default = _probe("1"), _probe("0")
    if not kept["kept"]:
        pytest.skip("not a glibc system: keep_freed_memory is a no-op")
    assert not default["kept"]
    block = 64 << 20
    assert default["retained"] < 0.25 * block  # glibc's default: unmapped on free
    assert kept["retained"] > 0.75 * block  # kept in the heap for the next step ...
    assert kept["again"] < 1.25 * block  # ... which reuses it instead of growing


def test_the_command_line_keeps_freed_memory_before_any_command(monkeypatch):
    from mmsf import cli

    calls = []
    monkeypatch.setattr(cli, "keep_freed_memory", lambda: calls.append("kept") or True)
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert calls == ["kept"]
