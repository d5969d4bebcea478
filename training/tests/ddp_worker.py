"""Run by test_ddp.py under torchrun: train a tiny net with DDP and save this rank's weights."""

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from _synth import synthetic_sets

from ppf_meam_train.nets import build_net
from ppf_meam_train.train import TrainConfig, train

out = sys.argv[1]
torch.set_num_threads(1)
cfg = TrainConfig(data=("unused",), out=os.path.join(out, "run"), epochs=1, batch=2, loss="bce", optimizer="adam", crop=32,
                  synthetic=0, val_every=0, seed=0, device="cpu", progress=False)
# 2 sets x 3 lights = 6 crops: 3 per rank, so 2 steps (batch 2, then 1) on each rank.
net = train(cfg, train_sets=synthetic_sets(2, seed=2), val_sets=[])
torch.manual_seed(cfg.seed)
initial = build_net("compact").state_dict()
changed = any(not torch.equal(a, b) for a, b in zip(initial.values(), net.state_dict().values()))
torch.save({"state": net.state_dict(), "changed": changed}, os.path.join(out, f"rank{os.environ['RANK']}.pt"))
