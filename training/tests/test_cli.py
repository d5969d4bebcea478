"""Bad input on the command line: one line on stderr naming what is wrong, exit status 2."""

from pathlib import Path

import onnx
import pytest
from _synth import write_captured
from onnx import TensorProto, helper

from ppf_meam_train.cli import main
from ppf_meam_train.nets import build_net
from ppf_meam_train.train import save_checkpoint


def _identity_model(path, dims):
    """A valid ONNX model that is no edge network: Identity of an input named 'x'."""
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, dims)
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    model = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]), opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def _fails(capsys, argv, match):
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err, err
    assert match in err, err


def test_bad_model_files_are_refused_by_name_before_the_data_is_read(tmp_path, capsys):
    fake = tmp_path / "fake.onnx"
    fake.write_bytes(b"fake\n")
    missing = str(tmp_path / "missing")  # no data folder: the model is checked first
    _fails(capsys, ["evaluate", missing, "--onnx", str(fake)], f"cannot read ONNX model {fake}")
    _fails(capsys, ["evaluate", missing, "--onnx", str(tmp_path / "none.onnx")], "no ONNX model file")
    _fails(capsys, ["evaluate", missing, "--onnx", str(_identity_model(tmp_path / "id.onnx", ["N", 1, "H", "W"]))], "is not a model exported by ppf-meam-train")
    _fails(capsys, ["bench", str(fake)], f"cannot read ONNX model {fake}")
    _fails(capsys, ["bench", str(_identity_model(tmp_path / "id2.onnx", ["H", "W"]))], "bench feeds one (1, 1, H, W) float32 frame")
    _fails(capsys, ["export", str(fake), str(tmp_path / "y.onnx")], f"cannot read ONNX model {fake}")  # exported again
    shipped = Path(__file__).resolve().parents[2] / "python" / "ppf_meam" / "models" / "dled_compact.onnx"
    _fails(capsys, ["bench", str(shipped), "--height", "7", "--runs", "1"], "takes multiples of its stride 8")


def test_output_paths_are_checked_first(tmp_path, capsys):
    net = build_net("compact", width=8)
    save_checkpoint(tmp_path / "c.pt", {"net": net.config(), "model": net.state_dict()})
    (tmp_path / "folder").mkdir()
    _fails(capsys, ["export", str(tmp_path / "c.pt"), str(tmp_path / "folder")], "is a folder: give the .onnx file to write")
    data = write_captured(tmp_path / "data", 1)
    (tmp_path / "plain").write_text("")
    _fails(capsys, ["train", str(data), "--out", str(tmp_path / "plain")], "is a file: give a folder for the run")
    # Any OSError (here: the folder's parent is a file) is one line too.
    _fails(capsys, ["train", str(data), "--out", str(tmp_path / "plain" / "run")], "ppf-meam-train train: error:")


@pytest.mark.parametrize("value", ["0.5", "1/120,1", "0.1,0.5,1"])
def test_exposure_takes_two_numbers(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as e:
        main(["train", str(tmp_path), "--out", str(tmp_path / "r"), "--exposure", value])
    assert e.value.code == 2
    assert f"argument --exposure: takes LOW,HIGH (two numbers, e.g. 0.008333,1), got {value!r}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, flag", [
    (["train", "d", "--out", "r", "--seed", "-1"], "--seed: must be at least 0"),
    (["train", "d", "--out", "r", "--val-max-sets", "-1"], "--val-max-sets: must be at least 0"),
    (["train", "d", "--out", "r", "--threads", "-1"], "--threads: must be at least 0"),
    (["train", "d", "--out", "r", "--exposure", "0.1,inf"], "--exposure: takes two finite numbers"),
    (["evaluate", "d", "--tolerances", "-1"], "--tolerances: takes comma-separated positive numbers"),
    (["evaluate", "d", "--tolerances", ","], "--tolerances: takes comma-separated positive numbers"),
    (["evaluate", "d", "--tolerances", "nan"], "--tolerances: takes comma-separated positive numbers"),
    (["evaluate", "d", "--threshold", "2"], "--threshold: must be a number in (0, 1)"),
    (["bench", "m.onnx", "--height", "0"], "--height: must be at least 1"),
    (["bench", "m.onnx", "--runs", "0"], "--runs: must be at least 1"),
])
def test_numbers_out_of_range_are_refused_by_the_parser(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and flag in capsys.readouterr().err


def test_settings_that_cannot_train_or_export_are_one_line_errors(tmp_path, capsys):
    import os

    import torch

    data = write_captured(tmp_path / "data", 1)
    run = str(tmp_path / "run")
    for args, message in ((["--lr", "inf"], "`lr` must be a finite number >= 0"), (["--max-minutes", "-5"], "`max_minutes` must be a finite number >= 0"),
                          (["--max-minutes", "nan"], "`max_minutes`"), (["--variant", "paper", "--width", "8"], "apply to --variant compact only")):
        _fails(capsys, ["train", str(data), "--out", run, *args], message)
    _fails(capsys, ["evaluate", str(data), "--no-baselines"], "nothing to evaluate")
    # A checkpoint of weights only cannot be resumed (its weights can start a run: --init).
    net = build_net("compact", width=8)
    weights = tmp_path / "w.pt"
    save_checkpoint(weights, {"net": net.config(), "model": net.state_dict()})
    _fails(capsys, ["train", str(data), "--out", run, "--width", "8", "--resume", str(weights)], "holds weights but not a run's state (no best, epoch")
    # The export's target: not its own source, not a device or pipe, and the opset asked for.
    _fails(capsys, ["export", str(weights), str(weights)], "is the model it is exported from")
    os.mkfifo(tmp_path / "pipe")
    _fails(capsys, ["export", str(weights), str(tmp_path / "pipe")], "is not a regular file (a device or pipe")
    assert (tmp_path / "pipe").is_fifo() and weights.stat().st_size > 0
    _fails(capsys, ["export", str(weights), str(tmp_path / "m.onnx"), "--opset", "999"], "`opset` 999: torch's exporter wrote opset")
    # Weights that diverged to NaN are refused, not exported (their parity "difference" was 0).
    with torch.no_grad():
        next(iter(net.parameters())).fill_(float("nan"))
    save_checkpoint(tmp_path / "nan.pt", {"net": net.config(), "model": net.state_dict()})
    _fails(capsys, ["export", str(tmp_path / "nan.pt"), str(tmp_path / "nan.onnx")], "holds non-finite weights (its training diverged)")
