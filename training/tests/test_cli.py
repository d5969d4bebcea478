"""Bad input on the command line: one line on stderr naming what is wrong, exit status 2."""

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
