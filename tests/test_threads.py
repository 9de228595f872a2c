"""CPU thread settings for a shared machine (mmsf.utils.threads)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mmsf.utils import threads


def _stat(tmp_path, running: int):
    path = tmp_path / "stat"
    path.write_text(f"cpu  1 2 3 4\nprocs_running {running}\nprocs_blocked 0\n", encoding="ascii")
    return str(path)


@pytest.mark.parametrize(("running", "cores", "free"), [(1, 2, 2), (2, 2, 1), (5, 2, 1), (3, 8, 6)])
def test_free_cores_subtracts_other_runnable_tasks(tmp_path, monkeypatch, running, cores, free):
    monkeypatch.setattr(threads, "usable_cores", lambda: cores)
    assert threads.free_cores(samples=3, interval_s=0.0, stat_path=_stat(tmp_path, running)) == free


def test_free_cores_without_proc_stat_counts_every_core(tmp_path, monkeypatch):
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    assert threads.free_cores(stat_path=str(tmp_path / "missing"), interval_s=0.0) == 4


def test_configure_cpu_threads_honours_a_request_and_refuses_nonsense():
    import torch

    before = torch.get_num_threads()
    try:
        assert threads.configure_cpu_threads(1) == 1 and torch.get_num_threads() == 1
        with pytest.raises(ValueError, match="--threads must be positive"):
            threads.configure_cpu_threads(0)
    finally:
        torch.set_num_threads(before)


def test_importing_the_cli_does_not_load_torch():
    probe = "import sys, mmsf.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"  # so the policy set by main() precedes the OpenMP runtime


def test_cli_main_sets_the_passive_wait_policy_and_keeps_a_users_choice(monkeypatch):
    from mmsf.cli import main

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    with pytest.raises(SystemExit):
        main(["--version"])
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    with pytest.raises(SystemExit):
        main(["--version"])
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_ddp_ranks_split_the_cores_evenly_whatever_the_load(monkeypatch):
    import torch

    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setattr(threads, "usable_cores", lambda: 8)
    monkeypatch.setattr(threads, "free_cores",
                        lambda **_: pytest.fail("a DDP rank must not measure the load"))
    before = torch.get_num_threads()
    try:
        assert threads.configure_cpu_threads(None) == 4
        assert threads.configure_cpu_threads(3) == 3  # an explicit --threads still wins
    finally:
        torch.set_num_threads(before)


def test_default_thread_count_ignores_the_machines_load():
    """Two busy processes beside this one: the default is still every usable core (a count taken from the
    load would make the same command train a different model on a busier day); ``auto`` opts in."""
    import torch

    busy = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
    before = torch.get_num_threads()
    try:
        assert threads.configure_cpu_threads(None) == threads.usable_cores() == torch.get_num_threads()
        assert 1 <= threads.choose_cpu_threads("auto") <= threads.usable_cores()
        assert threads.choose_cpu_threads("3") == 3
        for bad in ("0", "-2", "many", "1.5"):
            with pytest.raises(ValueError, match="--threads must be"):
                threads.choose_cpu_threads(bad)
    finally:
        torch.set_num_threads(before)
        for proc in busy:
            proc.kill()
            proc.wait()
