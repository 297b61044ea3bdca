"""One owner per output folder (data_gen.output_dir): the lock, stale locks, the ownership rule, with real processes.

Each process test is bounded: the holder sleeps at most ``HOLD_S`` and every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import datasets
import pytest

from data_gen.output_dir import (
    MARKER,
    OutputDirError,
    OutputLockError,
    claim_output_dir,
    lock_path,
    mark_output_dir,
    output_lock,
)
from data_gen.schema import dataset_io
from data_gen.schema.dataset_io import load_saved_dataset

REPO = Path(__file__).resolve().parents[2]
HOLD_S = 30  # the holder's longest life; the tests end it as soon as they are done
HOLDER = ("import sys, time\n"
          "from data_gen.output_dir import output_lock\n"
          "with output_lock(sys.argv[1], 'holder test'):\n"
          "    print('held', flush=True)\n"
          f"    time.sleep({HOLD_S})\n")


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.fixture()
def holder(tmp_path):
    """A second process holding the lock of ``tmp_path/out`` until the test ends (then killed)."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, env=_env(), text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield out, proc
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_a_second_owner_is_refused_and_named(holder):
    out, proc = holder
    with pytest.raises(OutputLockError) as err:
        with output_lock(out, "test"):
            pass
    msg = str(err.value)
    assert f"pid {proc.pid} on host {socket.gethostname()} (holder test" in msg and str(lock_path(out)) in msg


def test_a_killed_owner_leaves_a_stale_lock_that_is_named_and_taken_over(holder, capsys):
    out, proc = holder
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert lock_path(out).is_file()  # the killed process could not remove it
    with output_lock(out, "test"):
        record = json.loads(lock_path(out).read_text())
        assert record["pid"] == os.getpid()
    err = capsys.readouterr().err
    assert f"{lock_path(out)} was a stale lock of pid {proc.pid}" in err
    assert not lock_path(out).exists()  # released at the end


def test_a_lock_written_on_another_host_is_refused(tmp_path):
    out = tmp_path / "out"
    lock_path(out).write_text(json.dumps({"pid": 1, "host": "elsewhere", "command": "pldpo train", "started": 0}))
    with pytest.raises(OutputLockError, match="pldpo cannot check a process on another host"):
        with output_lock(out, "test"):
            pass
    assert json.loads(lock_path(out).read_text())["host"] == "elsewhere"  # left as it was


def test_claim_refuses_a_foreign_folder_an_input_and_another_kind(tmp_path):
    mine = tmp_path / "user"
    mine.mkdir()
    (mine / "config.json").write_text("{}")
    with pytest.raises(OutputDirError, match="not empty and was not created by pldpo"):
        with claim_output_dir(mine, "model"):
            pass
    assert (mine / "config.json").read_text() == "{}" and not (mine / MARKER).exists()
    data = tmp_path / "data"
    mark_output_dir(data, "dataset")
    with pytest.raises(OutputDirError, match="must not be the input"):
        with claim_output_dir(data, "model", inputs=[data]):
            pass
    with pytest.raises(OutputDirError, match="made by pldpo for 'dataset' output, not 'model'"):
        with claim_output_dir(data, "model"):
            pass
    with claim_output_dir(tmp_path / "new" / "model", "model") as out:  # new: made, marked, locked
        assert (out / MARKER).is_file() and lock_path(out).is_file()
    with claim_output_dir(tmp_path / "new" / "model", "model"):  # its own folder again
        pass


def test_two_generate_runs_into_one_folder_one_wins(tmp_path):
    """Two real ``pldpo generate`` with different seeds at the same moment: one exits 0, the other 2 (the lock,
    or the folder now holding another run), and every row and the config are the winner's."""
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "pldpo.cli", "generate", "--out", str(out), "--no-progress", "num_samples=8",
           "batch_size=4", "workers=1"]
    procs = [subprocess.Popen([*cmd, f"seed={seed}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(),
                              text=True) for seed in (1, 2)]
    results = [(p.wait(timeout=240), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    loser = next(err for code, err in results if code == 2)
    assert "is in use by pid" in loser or "holds a different run" in loser, loser
    winner_seed = 1 + [code for code, _ in results].index(0)
    rows = load_saved_dataset(out).to_list()
    assert len(rows) == 8
    assert f"seed: {winner_seed}" in (out / "config.yaml").read_text()
    assert json.loads((out / "summary.json").read_text())["samples"] == 8


def test_a_write_error_without_a_file_name_names_the_dataset(tmp_path, monkeypatch):
    """Arrow's "Error writing bytes to file … No space left on device" carries no file name."""
    def full(self, *args, **kwargs):
        raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(datasets.Dataset, "save_to_disk", full)
    out = tmp_path / "data"
    out.mkdir()
    with pytest.raises(ValueError, match=f"{out}: writing the dataset failed .*No space left on device"):
        dataset_io.save_dataset(datasets.Dataset.from_dict({"id": ["a"]}), out)
    assert list(out.iterdir()) == []  # the staging folder is gone
