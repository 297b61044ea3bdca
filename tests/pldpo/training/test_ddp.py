"""Two CPU processes (DDP over gloo, launched with configs/accelerate/cpu_ddp.yaml): the ranks end with identical
adapters, equal to one process on the same global batches."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pldpo.training.config import load_train_config
from pldpo.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[3]
TINY_CONFIG = REPO / "configs" / "train" / "tiny_cpu.yaml"

PROBE = """
import sys, time, torch
from accelerate import Accelerator
from pldpo.training.config import load_train_config
from pldpo.training.trainer import Trainer
_save_state = Accelerator.save_state
def _late_save_state(self, *args, **kwargs):  # rank 1 writes its part of each checkpoint late
    if self.process_index == 1:
        time.sleep(1.0)
    return _save_state(self, *args, **kwargs)
Accelerator.save_state = _late_save_state
cfg = load_train_config(sys.argv[1], sys.argv[2:])
tr = Trainer(cfg)
try:
    tr.train()
    sd = {n: p.detach().cpu() for n, p in tr.accelerator.unwrap_model(tr.model).named_parameters() if p.requires_grad}
    torch.save({"weights": sd, "world": tr.accelerator.num_processes},
               f"{cfg.train.output_dir}/rank{tr.accelerator.process_index}.pt")
finally:
    tr.close()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_cpu_ddp(tiny_model_dir, pref_dataset, tmp_path):
    out = tmp_path / "ddp"
    args = [f"model.name_or_path={tiny_model_dir}", f"data.path={pref_dataset}", "data.eval_fraction=0.25",
            "train.max_steps=4", "train.log_every=2", "train.eval_every=0", "train.save_every=2",
            "lora.dropout=0.0", "train.optimizer=adamw"]
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    for _attempt in range(2):  # a fresh port once, should another job take the free one in between
        # the shipped accelerate config for two CPU processes (its launcher path, then gloo)
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
               str(REPO / "configs" / "accelerate" / "cpu_ddp.yaml"), "--main_process_port", str(_free_port()),
               str(script), str(TINY_CONFIG), *args, f"train.output_dir={out}", "train.per_device_batch_size=2"]
        proc = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                              timeout=300)
        if proc.returncode == 0 or "address already in use" not in proc.stderr.lower():
            break
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = (torch.load(out / f"rank{r}.pt") for r in (0, 1))
    assert r0["world"] == r1["world"] == 2
    for k in r0["weights"]:
        assert torch.equal(r0["weights"][k], r1["weights"][k]), k
    assert (out / "adapter" / "adapter_model.safetensors").exists()
    # the main process renames a checkpoint only after every process wrote its part into it
    ckpts = sorted((out / "checkpoints").iterdir())
    assert [p.name for p in ckpts] == ["step-000002", "step-000004"]
    for ckpt in ckpts:
        assert {"random_states_0.pkl", "random_states_1.pkl", "scheduler.json"} <= {p.name for p in ckpt.iterdir()}

    # one process with twice the per-device batch sees the same global batches: same weights up to round-off
    cfg = load_train_config(TINY_CONFIG, [*args, f"train.output_dir={tmp_path / 'single'}",
                                          "train.per_device_batch_size=4"])
    single = Trainer(cfg)
    try:
        single.train()
        weights = {n: p.detach() for n, p in single.model.named_parameters() if p.requires_grad}
    finally:
        single.close()
    moved = 0.0
    for k, w in weights.items():
        # Adam normalises each update, so gradient round-off (mean of 4 vs mean of two means of 2)
        # shows up at < 0.1 of this tolerance; one process on half of each batch (what a missing
        # all-reduce would train) is > 1000 times off
        torch.testing.assert_close(w, r0["weights"][k], rtol=1e-3, atol=1e-3 * float(w.abs().max()), msg=k)
        if "lora_B" in k:
            moved = max(moved, float(w.abs().max()))
    assert moved > 0  # training changed the (zero-initialised) B matrices
