"""One process per output folder: a second refuses at once, a dead holder's lock is taken over."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from torchrl_aui.experiments import run_exp1
from torchrl_aui.io import LOCK_NAME, FolderLock, FolderLockedError, read_jsonl
from torchrl_aui.training import load_checkpoint, train

TESTS = str(Path(__file__).resolve().parent)


def holder(folder: Path) -> dict:
    text = (folder / LOCK_NAME).read_text() if (folder / LOCK_NAME).exists() else ""
    return json.loads(text) if text.strip() else {}


def start(code: str, *args: str) -> subprocess.Popen:
    """A Python process running ``code`` with tests/ on its path (so the tiny task is registered)."""
    prelude = f"import sys; sys.path.insert(0, {TESTS!r}); import conftest; "
    return subprocess.Popen([sys.executable, "-c", prelude + code, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_holder(folder: Path, proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        found = holder(folder)
        if found.get("pid") == proc.pid:
            return found
        if proc.poll() is not None:
            raise AssertionError(f"the first process ended before it held {folder}: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError(f"the first process never held {folder}")


def test_a_second_lock_is_refused_with_the_holder_and_released_locks_are_free(tmp_path):
    with FolderLock(tmp_path / "out", "train") as lock:
        assert holder(tmp_path / "out")["run_id"] == lock.run_id
        with pytest.raises(FolderLockedError, match=rf"out is in use by train \(pid {os.getpid()}, "
                                                    rf"host {socket.gethostname()}, since "):
            FolderLock(tmp_path / "out", "exp1").acquire()
        lock.check()
    assert holder(tmp_path / "out") == {}
    with FolderLock(tmp_path / "out", "exp1"):
        pass


def test_a_dead_holders_lock_is_taken_over_with_a_warning(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": socket.gethostname(), "command": "exp2",
                                                  "started": "2026-01-01 00:00:00", "run_id": "x"}))
    with pytest.warns(UserWarning, match=rf"took over the lock of exp2 \(pid {pid}, .*no longer running"):
        with FolderLock(tmp_path, "train") as lock:
            assert holder(tmp_path)["run_id"] == lock.run_id


def test_a_lock_file_naming_a_live_process_is_refused_even_when_the_lock_is_granted(tmp_path):
    """What a filesystem without working locks looks like: the holder is alive, the kernel lock is not held."""
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(),
                                                      "command": "train", "started": "now", "run_id": "x"}))
        with pytest.raises(FolderLockedError, match="may not support locks"):
            FolderLock(tmp_path, "exp1").acquire()
    finally:
        live.kill()


def test_check_stops_a_writer_whose_folder_was_taken(tmp_path):
    with FolderLock(tmp_path, "exp1") as lock:
        (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "other", "command": "exp1",
                                                      "started": "now", "run_id": "someone else"}))
        with pytest.raises(FolderLockedError, match=r"was taken by another process .* exp1 \(pid 1, host other"):
            lock.check()


def test_two_trains_into_one_folder_the_second_refuses_and_the_first_finishes(tmp_path):
    out = tmp_path / "run"
    first = start("from torchrl_aui.training import train; "
                  "train('test_point1d', 'cpu', out_dir=sys.argv[1], episodes=3, seed=0, progress=False, logger=None)",
                  str(out))
    try:
        found = wait_for_holder(out, first)
        with pytest.raises(FolderLockedError, match=rf"run is in use by train \(pid {found['pid']}"):
            train("test_point1d", "cpu", out_dir=out, episodes=3, seed=0, progress=False, logger=None)
        _, err = first.communicate(timeout=300)
        assert first.returncode == 0, err
    finally:
        first.kill()
    ckpt = load_checkpoint(out / "checkpoint.pt", task="test_point1d")
    assert ckpt["iteration"] == 3 and [r["iteration"] for r in ckpt["rows"]] == [0, 1, 2, 3]
    assert (out / "metrics.csv").read_text().count("\n") == 5
    resumed = train("test_point1d", "cpu", out_dir=out, episodes=3, seed=0, progress=False, logger=None, resume=True)
    assert [r["iteration"] for r in resumed.rows] == [0, 1, 2, 3]  # the folder is free and whole again


def test_two_exp1_into_one_folder_the_second_refuses_and_every_job_is_recorded_once(checkpoint, tmp_path):
    out = tmp_path / "exp1"
    gates = ["baseline", "nskip:n=2"]
    first = start("import json; from torchrl_aui.experiments import run_exp1; "
                  "run_exp1(sys.argv[1], json.loads(sys.argv[2]), [0, 1], out=sys.argv[3], plots=False)",
                  checkpoint, json.dumps(gates), str(out))
    try:
        found = wait_for_holder(out, first)
        with pytest.raises(FolderLockedError, match=rf"exp1 is in use by exp1 \(pid {found['pid']}"):
            run_exp1(checkpoint, gates, [0, 1], out=out, plots=False)
        _, err = first.communicate(timeout=300)
        assert first.returncode == 0, err
    finally:
        first.kill()
    records = read_jsonl(out / "episodes.jsonl")
    assert Counter((r["spec"], r["seed"]) for r in records) == Counter(
        {(g, s): 1 for g in gates for s in (0, 1)})
    again = run_exp1(checkpoint, gates, [0, 1], out=out, plots=False)
    assert len(again.records) == 4 and len(read_jsonl(out / "episodes.jsonl")) == 4
