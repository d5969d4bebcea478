import json
import os
import subprocess
import sys
from pathlib import Path

import torch


def test_two_cpu_processes_end_with_identical_weights(tmp_path):
    worker = Path(__file__).with_name("ddp_worker.py")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1", "--nproc-per-node", "2", str(worker), str(tmp_path)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=170)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    a, b = (torch.load(tmp_path / f"rank{k}.pt") for k in (0, 1))
    assert a["changed"] and b["changed"]
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
    # Only rank 0 writes: one log line for the one epoch; the loss averaged over both ranks.
    (rec,) = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert rec["epoch"] == 1 and rec["train_loss"] > 0
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["world_size"] == 2
