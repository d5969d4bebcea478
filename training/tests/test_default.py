import json

import pytest
from _synth import write_captured

from ppf_meam_train import default


@pytest.fixture
def tiny_recipe(monkeypatch, tmp_path):
    """make-default with two small captured folders instead of the simulator, and a tiny run."""
    folders = {
        default.TRAIN_SPEC: write_captured(tmp_path / "src" / "train", 3, seed=5),
        default.VAL_SPEC: write_captured(tmp_path / "src" / "val", 1, seed=6),
        default.TEST_SPEC: write_captured(tmp_path / "src" / "test", 1, seed=7),
    }
    monkeypatch.setattr(default, "make_sim_data", lambda out, spec, **kw: [folders[spec]])
    monkeypatch.setattr(default, "RECIPE", {**default.RECIPE, "epochs": 2, "crop": 32, "repeats": 1, "val_every": 1})
    from ppf_meam_train import bench

    real = bench.bench_onnx
    monkeypatch.setattr(bench, "bench_onnx", lambda path, **kw: real(path, height=64, width=64, runs=2, warmup=1, threads=1))
    monkeypatch.setattr(default.time, "sleep", lambda s: None)
    return tmp_path / "work"


def test_make_default_writes_model_card_and_reuses_the_run(tiny_recipe, tmp_path):
    m = default.make_default(tiny_recipe, model_out=tmp_path / "models", threads=1, progress=False, command="ppf-meam-train make-default --out W")
    assert m["epochs_done"] == 2 and m["parity_max_abs_diff"] < 1e-4
    assert sorted(m["test"]) == ["canny", "canny-auto", "canny-auto-blur", "dled"]
    assert sorted(m["validation_last_epoch"]) == ["bright", "dark_0", "dark_1"]
    card = (tmp_path / "models" / "dled_compact.md").read_text()
    assert "ppf-meam-train make-default --out W" in card and "| dled | bright |" in card
    assert (tmp_path / "models" / "dled_compact.onnx").stat().st_size > 10_000
    assert json.loads((tiny_recipe / "metrics.json").read_text())["size_bytes"] == m["size_bytes"]
    before = (tiny_recipe / "run" / "checkpoint.pt").stat().st_mtime_ns
    again = default.make_default(tiny_recipe, threads=1, progress=False)
    assert again["epochs_done"] == 2 and (tiny_recipe / "run" / "checkpoint.pt").stat().st_mtime_ns == before  # not retrained
    assert again["seconds"]["train"] == pytest.approx(m["seconds"]["train"])


def test_a_run_saved_before_a_new_config_field_is_still_the_same_run(tmp_path):
    import torch

    from ppf_meam_train.train import TrainConfig

    cfg = TrainConfig(data=("d",), out=str(tmp_path), epochs=3)
    saved = cfg.to_json()
    del saved["init"]  # a checkpoint written before TrainConfig had `init`
    torch.save({"config": saved}, tmp_path / "checkpoint.pt")
    assert default._same_run(tmp_path / "checkpoint.pt", cfg)
    assert not default._same_run(tmp_path / "checkpoint.pt", TrainConfig(data=("d",), out=str(tmp_path), epochs=4))
    saved["no_such_field"] = 1  # written by a version with a field this one lacks
    torch.save({"config": saved}, tmp_path / "checkpoint.pt")
    assert not default._same_run(tmp_path / "checkpoint.pt", cfg)


def test_a_damaged_checkpoint_is_not_continued(tmp_path, caplog):
    import torch

    from ppf_meam_train.train import TrainConfig

    cfg = TrainConfig(data=("d",), out=str(tmp_path), epochs=3)
    path = tmp_path / "checkpoint.pt"
    torch.save({"config": cfg.to_json(), "model": {"w": torch.full((256,), 7.0)}}, path)
    assert default._same_run(path, cfg)
    # A flipped bit in the weights: torch.load takes it (a zip member's CRC it does not check).
    data = bytearray(path.read_bytes())
    data[data.index(torch.full((4,), 7.0).numpy().tobytes()) + 6] ^= 0x10
    path.write_bytes(bytes(data))
    assert torch.load(path, weights_only=False)["model"]["w"].sum() != 7.0 * 256
    with caplog.at_level("WARNING", logger="ppf_meam_train.default"):
        assert not default._same_run(path, cfg)
    assert "fails its CRC check" in caplog.text


def test_make_default_refuses_a_pipe_where_it_would_copy_the_model_before_training(tmp_path, monkeypatch):
    import os

    monkeypatch.setattr(default, "make_sim_data", lambda *a, **kw: pytest.fail("the data was made before the check"))
    models = tmp_path / "models"
    models.mkdir()
    os.mkfifo(models / "dled_compact.md")
    with pytest.raises(ValueError, match=r"`model_out`: .*dled_compact.md is not a regular file"):
        default.make_default(tmp_path / "work", model_out=models, threads=1, progress=False)
    assert (models / "dled_compact.md").is_fifo()
