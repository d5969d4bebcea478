import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from _synth import write_captured

from ppf_meam_train.cli import main
from ppf_meam_train.export import DIGEST_KEY, LAYOUTS, add_digest, export_onnx, load_onnx_net, onnx_parity, onnx_session, probability_of, read_metadata
from ppf_meam_train.nets import build_net


def _perturbed_compact():
    torch.manual_seed(0)
    net = build_net("compact")
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))  # non-zero biases and gains, not just the init
    return net.eval()


@pytest.mark.parametrize("layout", ["logit_blocks", "probability"])
def test_export_parity_dynamic_shapes_and_metadata(tmp_path, layout):
    net = _perturbed_compact()
    path = export_onnx(net, tmp_path / "m.onnx", metadata={"training_command": "ppf-meam-train train x"}, layout=layout)
    assert onnx_parity(net, path, shapes=((1, 1, 64, 96), (2, 1, 40, 56), (1, 1, 128, 8))) < 1e-4
    model = onnx.load(str(path))
    assert [i.name for i in model.graph.input] == ["image"] and [o.name for o in model.graph.output] == [LAYOUTS[layout]]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[1].dim_value == 1 and all(d.dim_param for d in (dims[0], dims[2], dims[3]))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    meta = read_metadata(path)
    assert meta["variant"] == "compact" and meta["stride"] == "8" and meta["training_command"] == "ppf-meam-train train x"
    assert json.loads(meta["net_config"]) == net.config()
    assert meta["output_layout"] == layout and meta["output_block"] == ("4" if layout == "logit_blocks" else "1")
    assert not list(tmp_path.glob(".*"))
    # Probabilities, or the logits of 4 x 4 cells whose unshuffled sigmoid is the probability.
    x = np.random.rand(1, 1, 16, 24).astype(np.float32)
    y = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]
    assert y.shape == ((1, 16, 4, 6) if layout == "logit_blocks" else (1, 1, 16, 24))
    with torch.no_grad():
        np.testing.assert_allclose(probability_of(y, meta), net(torch.from_numpy(x)).numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="opset"):
        export_onnx(net, tmp_path / "old.onnx", opset=13)
    with pytest.raises(ValueError, match="layout"):
        export_onnx(net, tmp_path / "odd.onnx", layout="blocks")


def test_an_exported_model_exports_again_in_the_other_layout_with_its_record(tmp_path):
    net = _perturbed_compact()
    first = export_onnx(net, tmp_path / "p.onnx", metadata={"training_command": "ppf-meam-train train x", "epochs": 7}, layout="probability")
    again = tmp_path / "b.onnx"
    assert main(["export", str(first), str(again)]) == 0  # includes the parity check
    meta = read_metadata(again)
    assert meta["output_layout"] == "logit_blocks" and meta["training_command"] == "ppf-meam-train train x" and meta["epochs"] == "7"
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), load_onnx_net(again).state_dict().values()))


def test_an_exported_model_loads_back_as_the_same_network(tmp_path):
    net = _perturbed_compact()
    path = export_onnx(net, tmp_path / "m.onnx")
    back = load_onnx_net(path)
    assert back.config() == net.config()
    for (k, a), b in zip(net.state_dict().items(), back.state_dict().values()):
        assert torch.equal(a, b), k
    # The shipped default model too (the runtime package's file in this checkout).
    shipped = Path(__file__).resolve().parents[2] / "python" / "ppf_meam" / "models" / "dled_compact.onnx"
    if shipped.is_file():
        assert onnx_parity(load_onnx_net(shipped), shipped) < 1e-4


def test_a_damaged_or_foreign_model_is_refused(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="cannot read ONNX model"):
        load_onnx_net(bad)
    path = export_onnx(_perturbed_compact(), tmp_path / "m.onnx")
    model = onnx.load(str(path))
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "foreign.onnx"))
    with pytest.raises(ValueError, match="net_config"):
        load_onnx_net(tmp_path / "foreign.onnx")
    # Metadata naming no network this version builds.
    for text in ('{"width": 16}', '{"variant": "compact", "no_such_option": 1}', "[1]", "not json"):
        model.metadata_props.add(key="net_config", value=text)
        onnx.save(model, str(tmp_path / "odd.onnx"))
        with pytest.raises(ValueError, match="is not a network this version builds"):
            load_onnx_net(tmp_path / "odd.onnx")
        del model.metadata_props[:]
    # The paper variant's batch norm is folded away by the exporter: refused, with the way out.
    torch.manual_seed(0)
    paper = export_onnx(build_net("paper").eval(), tmp_path / "paper.onnx")
    with pytest.raises(ValueError, match="checkpoint"):
        load_onnx_net(paper)


def test_a_model_damaged_after_its_export_is_refused_by_its_digest(tmp_path):
    path = export_onnx(_perturbed_compact(), tmp_path / "m.onnx")
    assert len(read_metadata(path)[DIGEST_KEY]) == 64
    onnx_session(path)  # its own digest matches
    # One flipped bit in a weight: the file still parses and runs, with other edges.
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x04
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(bytes(data))
    onnx.load(str(bad))
    for read in (load_onnx_net, onnx_session, read_metadata):
        with pytest.raises(ValueError, match=r"bad\.onnx is damaged: its bytes do not match the sha256"):
            read(bad)
    # A byte of the digest itself damaged (no longer text): the same.
    good = path.read_bytes()
    at = good.index(DIGEST_KEY.encode()) + len(DIGEST_KEY) + 4
    bad.write_bytes(good[:at] + b"\xff" + good[at + 1:])
    with pytest.raises(ValueError, match=r"bad\.onnx is damaged"):
        load_onnx_net(bad)
    # Without the entry (a damaged key name): refused here and in the runtime, since this
    # version's exports all carry it.
    model = onnx.load(str(path))
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != DIGEST_KEY]
    del model.metadata_props[:]
    for k, v in kept:
        model.metadata_props.add(key=k, value=v)
    lost = tmp_path / "lost.onnx"
    onnx.save(model, str(lost))
    with pytest.raises(ValueError, match=r"lost\.onnx is damaged: it has lost its content_sha256 entry"):
        read_metadata(lost)
    # A model exported by 0.1.0 before the entry existed opens unchecked; add_digest stamps it
    # in place, weights unchanged.
    for p in model.metadata_props:
        if p.key == "producer":
            p.value = "ppf-meam-train 0.1.0"
    old = tmp_path / "old.onnx"
    onnx.save(model, str(old))
    assert DIGEST_KEY not in read_metadata(old)
    before = load_onnx_net(old).state_dict()
    add_digest(old)
    assert len(read_metadata(old)[DIGEST_KEY]) == 64
    assert all(torch.equal(a, b) for a, b in zip(before.values(), load_onnx_net(old).state_dict().values()))
    stamped = old.read_bytes()
    old.write_bytes(stamped.replace(b"ppf-meam-train 0.1.0", b"ppf-meam-train 0.1.1"))
    with pytest.raises(ValueError, match="do not match the sha256"):
        read_metadata(old)
    assert not list(tmp_path.glob(".*"))


def test_the_runtime_reads_digests_by_the_same_rule(tmp_path):
    # The runtime keeps its own copy of the rule (this package does not need it installed).
    dled = pytest.importorskip("ppf_meam.dled", reason="the runtime package (pip install .) checks exports too")
    from ppf_meam import ModelFileError

    from ppf_meam_train import export

    assert (export.DIGEST_KEY, export.DIGEST_UNSET, export.DIGEST_SINCE) == (dled.DIGEST_KEY, dled.DIGEST_UNSET, dled.DIGEST_SINCE)
    path = export_onnx(_perturbed_compact(), tmp_path / "m.onnx")
    assert dled.DLED(path).stride == 8
    good = path.read_bytes()
    for name, data in (("flipped", bytearray(good)), ("lost", good.replace(DIGEST_KEY.encode(), b"content_sha257"))):
        if name == "flipped":
            data[len(data) // 2] ^= 0x04
        bad = tmp_path / f"{name}.onnx"
        bad.write_bytes(bytes(data))
        with pytest.raises(ValueError) as ours:
            read_metadata(bad)
        with pytest.raises(ModelFileError) as theirs:
            dled.DLED(bad)
        assert str(ours.value).split("is damaged: ")[1] in str(theirs.value), (ours.value, theirs.value)


def test_cli_train_export_evaluate(tmp_path, capsys):
    data = write_captured(tmp_path / "data", 4, seed=3)
    val = write_captured(tmp_path / "val", 1, seed=4)
    out = tmp_path / "run"
    rc = main(["train", str(data), "--val", str(val), "--out", str(out), "--epochs", "1", "--crop", "32", "--batch", "2",
               "--loss", "bce+dice", "--optimizer", "adam", "--width", "8", "--no-progress"])
    assert rc == 0 and (out / "checkpoint.pt").is_file() and (out / "best.pt").is_file()
    onnx_path = tmp_path / "m.onnx"
    assert main(["export", str(out / "best.pt"), str(onnx_path)]) == 0  # includes the parity check
    meta = read_metadata(onnx_path)
    assert meta["training_command"].startswith("ppf-meam-train train ") and "--loss bce+dice" in meta["training_command"]
    assert meta["loss"] == "bce+dice" and meta["epochs"] == "1" and json.loads(meta["net_config"])["width"] == 8
    capsys.readouterr()
    assert main(["evaluate", str(val), "--onnx", str(onnx_path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert sorted(res) == ["canny", "canny-auto", "canny-auto-blur", "dled"]
    assert sorted(res["canny"]) == ["bright", "dark_0", "dark_1"]
    # The fixed Canny on the well-lit shot is the ground truth itself.
    assert res["canny"]["bright"]["1"]["f"] == pytest.approx(1.0)
    assert main(["export", str(tmp_path / "missing.pt"), str(tmp_path / "x.onnx")]) == 2
    # --init: a run with learning rate 0 ends on the exported model's weights.
    tuned = tmp_path / "tuned"
    assert main(["train", str(data), "--out", str(tuned), "--epochs", "1", "--crop", "32", "--width", "8", "--optimizer", "adam",
                 "--lr", "0", "--val-every", "0", "--init", str(onnx_path), "--no-progress"]) == 0
    from ppf_meam_train.train import load_checkpoint

    start, tuned_net = load_onnx_net(onnx_path), load_checkpoint(tuned / "checkpoint.pt")[0]
    assert all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), tuned_net.state_dict().values()))


@pytest.mark.parametrize("layout", ["logit_blocks", "probability"])
def test_an_exported_model_runs_in_the_runtime_detector_with_the_same_edges(tmp_path, layout):
    dled = pytest.importorskip("ppf_meam.dled", reason="the runtime package ppf-meam is not installed")
    net = _perturbed_compact()
    path = export_onnx(net, tmp_path / "m.onnx", layout=layout)
    det = dled.DLED(path, num_threads=1)
    assert (det.variant, det.stride, det.output_block) == ("compact", 8, 4 if layout == "logit_blocks" else 1)
    # A gray image of blocks and noise whose size is no multiple of the stride: the runtime
    # pads it (reflecting) and crops the output back.
    rng = np.random.default_rng(3)
    h, w = 61, 83
    img = np.kron(rng.integers(0, 256, (8, 11)), np.ones((8, 8)))[:h, :w]
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    x = np.pad(img.astype(np.float32) / 255, ((0, -h % 8), (0, -w % 8)), mode="reflect")
    with torch.no_grad():
        p = net(torch.from_numpy(x[None, None])).numpy()[0, 0, :h, :w]
    np.testing.assert_allclose(det.probability(img), p, atol=1e-4)
    # The same edges: binarised at e_thre and thinned, pixel for pixel (no pixel's
    # probability lies so near the threshold that the two could round it apart).
    assert not (np.abs(p - det.threshold) < 1e-4).any()
    edges = det(img)
    assert edges.dtype == bool and edges.shape == (h, w) and 0 < edges.sum() < edges.size
    np.testing.assert_array_equal(edges, dled.thin_edges(p > det.threshold))
    np.testing.assert_array_equal(dled.DLED(path, thin=False, num_threads=1)(img), p > det.threshold)


def test_the_runtime_refuses_an_output_layout_it_cannot_read(tmp_path):
    dled = pytest.importorskip("ppf_meam.dled", reason="the runtime package ppf-meam is not installed")
    model = onnx.load(str(export_onnx(_perturbed_compact(), tmp_path / "m.onnx")))
    for key, value in (("output_layout", "rgb_blocks"), ("output_block", "3")):
        odd = onnx.ModelProto()
        odd.CopyFrom(model)
        next(p for p in odd.metadata_props if p.key == key).value = value
        onnx.save(odd, str(tmp_path / "odd.onnx"))
        add_digest(tmp_path / "odd.onnx")  # edited metadata no longer matches the export's digest
        with pytest.raises(dled.ModelFileError, match="cannot read"):
            dled.DLED(tmp_path / "odd.onnx")
    # Metadata that names 4 x 4 cells on a model with 1-pixel output: refused when it runs.
    odd = onnx.ModelProto()
    odd.CopyFrom(onnx.load(str(export_onnx(_perturbed_compact(), tmp_path / "p.onnx", layout="probability"))))
    next(p for p in odd.metadata_props if p.key == "output_layout").value = "logit_blocks"
    next(p for p in odd.metadata_props if p.key == "output_block").value = "4"
    onnx.save(odd, str(tmp_path / "odd.onnx"))
    add_digest(tmp_path / "odd.onnx")
    with pytest.raises(dled.ModelFileError, match="gave an output of shape"):
        dled.DLED(tmp_path / "odd.onnx")(np.zeros((16, 16), np.uint8))
