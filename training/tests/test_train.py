import json
import zipfile

import pytest
import torch
from _synth import synthetic_sets

from ppf_meam_train.augment import DarkenConfig
from ppf_meam_train.data import CropDataset
from ppf_meam_train.losses import LOSSES, get_loss
from ppf_meam_train.nets import build_net
from ppf_meam_train.train import TrainConfig, load_checkpoint, save_checkpoint, train


def _fixed_batch(sets, n=16, crop=32):
    ds = CropDataset(sets, crop=crop, synthetic=1, seed=99)
    xs, ys = zip(*(ds[i] for i in range(n)))
    return torch.stack(xs), torch.stack(ys)


def _loss_of(net, loss, batch):
    with torch.no_grad():
        return float(get_loss(loss)(net.logits(batch[0]), batch[1]))


@pytest.mark.parametrize("loss", sorted(LOSSES))
def test_losses_are_finite_and_zero_at_truth(loss):
    t = (torch.rand(2, 1, 16, 16) > 0.9).float()
    perfect = (t * 2 - 1) * 30  # logits far on the right side
    worst = -perfect
    fn = get_loss(loss)
    assert torch.isfinite(fn(perfect, t)) and float(fn(perfect, t)) < 0.05 < float(fn(worst, t))


@pytest.mark.parametrize(
    "loss,optimizer,lr,epochs",
    [("mse", "adadelta", None, 2), ("bce+dice", "adam", 5e-3, 4)],
    ids=["paper-defaults", "bce+dice-adam"],
)
def test_a_few_steps_lower_the_loss(tmp_path, tiny_sets, loss, optimizer, lr, epochs):
    cfg = TrainConfig(data=("unused",), out=str(tmp_path), epochs=epochs, batch=4, loss=loss, optimizer=optimizer, lr=lr, crop=32, repeats=4, val_every=0, seed=3, progress=False)
    batch = _fixed_batch(tiny_sets)
    torch.manual_seed(cfg.seed)
    before = _loss_of(build_net("compact"), loss, batch)  # train() builds the same initial net from the seed
    net = train(cfg, train_sets=tiny_sets, val_sets=[])
    after = _loss_of(net, loss, batch)
    assert after < 0.9 * before, (before, after)
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == list(range(1, epochs + 1))


def test_a_diverged_run_stops_with_its_last_checkpoint_kept(tmp_path, tiny_sets):
    cfg = TrainConfig(data=("unused",), out=str(tmp_path), epochs=3, batch=4, loss="mse", optimizer="adam", lr=1e30, crop=32, repeats=4, val_every=0, seed=3, progress=False)
    with pytest.raises(RuntimeError, match=r"training diverged: the loss is nan in epoch 1 \(a learning rate too high\? --lr 1e\+30\)"):
        train(cfg, train_sets=tiny_sets, val_sets=[])
    assert not (tmp_path / "checkpoint.pt").exists()  # no checkpoint of NaN weights


def test_validation_logs_f_per_light(tmp_path, tiny_sets):
    cfg = TrainConfig(data=("unused",), out=str(tmp_path), epochs=1, batch=4, loss="bce", optimizer="adam", crop=32, repeats=2, seed=0, progress=False)
    train(cfg, train_sets=tiny_sets[:6], val_sets=tiny_sets[6:])
    (rec,) = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert sorted(rec["val"]) == ["bright", "dark_0", "dark_1"]
    for per in rec["val"].values():
        assert sorted(per) == ["1", "2", "3"] and all(0 <= v["f"] <= 1 for v in per.values())
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "config.json").is_file()


def test_resume_continues_exactly(tmp_path, tiny_sets):
    common = dict(data=("unused",), batch=2, loss="bce", optimizer="adam", lr=1e-3, crop=32, repeats=1, val_every=0, seed=7, progress=False)
    straight = train(TrainConfig(out=str(tmp_path / "a"), epochs=2, **common), train_sets=tiny_sets, val_sets=[])
    train(TrainConfig(out=str(tmp_path / "b"), epochs=1, **common), train_sets=tiny_sets, val_sets=[])
    _, first = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert first["epoch"] == 1 and len(first["history"]) == 1
    resumed = train(TrainConfig(out=str(tmp_path / "b"), epochs=2, resume="auto", **common), train_sets=tiny_sets, val_sets=[])
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    _, ckpt = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert ckpt["epoch"] == 2 and len(ckpt["history"]) == 2 and ckpt["optimizer"]["state"]
    assert not list((tmp_path / "b").glob(".*tmp*"))  # atomic writes leave no temporaries
    # A checkpoint of another network shape is refused, not silently loaded.
    with pytest.raises(ValueError, match="network"):
        train(TrainConfig(out=str(tmp_path / "b"), epochs=3, resume="auto", net_kwargs={"width": 8}, **common), train_sets=tiny_sets, val_sets=[])


def test_training_starts_from_given_weights(tmp_path, tiny_sets):
    from ppf_meam_train.export import export_onnx

    torch.manual_seed(11)
    start = build_net("compact")
    with torch.no_grad():
        for p in start.parameters():
            p.add_(0.1 * torch.randn_like(p))
    path = export_onnx(start.eval(), tmp_path / "start.onnx")
    # A learning rate of 0: the run ends where it began, on the given weights, not the seed's.
    common = dict(data=("unused",), epochs=1, batch=2, loss="bce", optimizer="adam", lr=0.0, crop=32, val_every=0, seed=0, progress=False)
    for init in (str(path), None):
        net = train(TrainConfig(out=str(tmp_path / f"run{init is None}"), init=init, **common), train_sets=tiny_sets[:2], val_sets=[])
        same = all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), net.state_dict().values()))
        assert same == (init is not None)
    # ... and from a checkpoint of this package.
    ckpt = tmp_path / "runFalse" / "checkpoint.pt"
    net = train(TrainConfig(out=str(tmp_path / "again"), init=str(ckpt), **common), train_sets=tiny_sets[:2], val_sets=[])
    assert all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), net.state_dict().values()))
    # Another network, or no such file, is refused by name.
    with pytest.raises(ValueError, match="`init`.*holds network"):
        train(TrainConfig(out=str(tmp_path / "w8"), init=str(path), net_kwargs={"width": 8}, **common), train_sets=tiny_sets[:2], val_sets=[])
    with pytest.raises(ValueError, match="`init`: no file"):
        train(TrainConfig(out=str(tmp_path / "none"), init=str(tmp_path / "missing.onnx"), **common), train_sets=tiny_sets[:2], val_sets=[])
    # A resumed run continues from its own checkpoint: `init` is not read.
    resumed = train(
        TrainConfig(out=str(tmp_path / "runFalse"), init=str(tmp_path / "missing.onnx"), resume="auto", **(common | {"epochs": 2})),
        train_sets=tiny_sets[:2], val_sets=[],
    )
    assert all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), resumed.state_dict().values()))


def test_checkpoint_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        load_checkpoint(bad)
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a ppf-meam-train"):
        load_checkpoint(tmp_path / "foreign.pt")
    # Flipped bytes inside the weights: torch.load reads them, the zip's CRCs do not match.
    path = tmp_path / "flipped.pt"
    save_checkpoint(path, {"net": {"variant": "compact"}, "model": {"w": torch.arange(256.0)}})
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        member = next(i for i in z.infolist() if i.filename.endswith("/data/0"))
    start = member.header_offset + 30 + len(member.filename) + len(member.extra)
    data[start + 100 : start + 110] = bytes(b ^ 0x55 for b in data[start + 100 : start + 110])
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"checkpoint .*flipped.pt is damaged: its part .*data/0 fails its CRC check"):
        load_checkpoint(path)


def test_the_run_folder_and_a_resume_are_checked_before_training(tmp_path, tiny_sets, caplog):
    common = dict(data=("unused",), epochs=1, batch=2, loss="bce", optimizer="adam", crop=32, val_every=0, seed=0, progress=False)
    run = lambda out, **kw: train(TrainConfig(out=str(out), **(common | kw)), train_sets=tiny_sets[:2], val_sets=[])
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"--out .*file is a file"):
        run(tmp_path / "file")
    run(tmp_path / "r")
    config = (tmp_path / "r" / "config.json").read_text()
    with pytest.raises(ValueError, match=r"--out .*r already holds a run \(checkpoint.pt, best.pt, log.jsonl\): pass --resume"):
        run(tmp_path / "r")
    # Other settings than the run's are named with the saved value; the run is left as it was.
    with pytest.raises(ValueError, match=r"--batch: 4 here, 2 in the run; --optimizer: adadelta here, adam in the run; --lr: 1.0 here, 0.001 in the run"):
        run(tmp_path / "r", resume="auto", epochs=2, batch=4, optimizer="adadelta")
    with pytest.raises(ValueError, match=r"--exposure: \[0.5, 1.0\] here, \[0.025, 1.0\] in the run"):
        run(tmp_path / "r", resume="auto", epochs=2, darken=DarkenConfig(exposure=(0.5, 1.0)))
    assert (tmp_path / "r" / "config.json").read_text() == config
    run(tmp_path / "r", resume="auto", epochs=2, lr=1e-3, threads=1)  # the default lr given explicitly, another thread count: the same run
    assert len((tmp_path / "r" / "log.jsonl").read_text().splitlines()) == 2
    with pytest.raises(ValueError, match=r"already has 2 epochs, more than --epochs 1"):
        run(tmp_path / "r", resume="auto")
    log = (tmp_path / "r" / "log.jsonl").read_text()
    run(tmp_path / "r", resume="auto", epochs=2)  # nothing left to train: it says so, and trains nothing
    assert (tmp_path / "r" / "log.jsonl").read_text() == log and "already has its 2 epochs: nothing to train" in caplog.text
    # Resumed from an earlier checkpoint: the log holds each epoch once, as the checkpoint's history.
    run(tmp_path / "r1", epochs=1)
    (tmp_path / "r1" / "checkpoint.pt").rename(tmp_path / "epoch1.pt")
    run(tmp_path / "r", resume=str(tmp_path / "epoch1.pt"), epochs=2, lr=1e-3)
    assert [json.loads(line)["epoch"] for line in (tmp_path / "r" / "log.jsonl").read_text().splitlines()] == [1, 2]


def test_config_round_trips_through_json(tmp_path):
    cfg = TrainConfig(data=("a", "b"), out="o", val=("v",), lights=("A", "C"), net_kwargs={"width": 8}, ground_truth="geometric")
    assert TrainConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    with pytest.raises(ValueError, match="optimizer"):
        TrainConfig(data=("a",), out="o", optimizer="sgd")
    with pytest.raises(ValueError, match="ground_truth"):
        TrainConfig(data=("a",), out="o", ground_truth="sobel")
    with pytest.raises(ValueError, match="stride"):
        train(TrainConfig(data=("a",), out=str(tmp_path), crop=30), train_sets=synthetic_sets(1), val_sets=[])
