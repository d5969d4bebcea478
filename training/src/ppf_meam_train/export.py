"""ONNX export of a trained edge network, and a parity check against onnxruntime.

The exported model has one input ``image``: ``(N, 1, H, W)`` float32 gray / 255 in [0, 1], and one
output in one of two layouts (metadata ``output_layout``):

``probability``
    ``edges``: ``(N, 1, H, W)`` float32 edge probability in [0, 1].
``logit_blocks`` (the default for nets that end in a depth-to-space, as the compact one)
    ``edge_logits``: ``(N, b * b, H / b, W / b)`` float32, the logits before the last
    depth-to-space (``b`` = metadata ``output_block``): channel ``dy * b + dx`` is the pixel
    ``(dy, dx)`` of each ``b x b`` cell (ONNX DepthToSpace mode CRD, torch's ``pixel_shuffle``),
    and the probability is the sigmoid of the unshuffled map (:func:`probability_of`). The
    runtime thresholds the blocks' logits and unshuffles them in one pass; onnxruntime's
    DepthToSpace and Sigmoid over the full-resolution floats cost more (about a tenth of the
    network's time per 1280 x 1024 frame on 2 cores).

N, H and W are dynamic; H and W must be multiples of the ``stride`` stored in the model's
metadata (pad, run, crop back). ``metadata_props`` also name the ``variant``, the network's
``net_config`` (JSON), the ``training_command``, the suggested binarisation ``threshold``
(DLED's 30 / 255) and the ``ground_truth`` rule it was trained on; ``content_sha256`` is the
sha256 of the file with that value written as 64 zeros, so that a damaged file is refused where
it is read (here and in the runtime's ``DLED``) rather than giving other edges.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import __version__
from ._files import atomic_target, replaceable
from .metrics import E_THRE
from .nets import CompactNet, EdgeNet

__all__ = [
    "DEFAULT_OPSET", "DIGEST_KEY", "LAYOUTS", "add_digest", "export_checkpoint", "export_onnx", "load_onnx_net", "onnx_parity", "onnx_session", "probability_of", "read_metadata",
    "reexport_onnx",
]

logger = logging.getLogger(__name__)

DEFAULT_OPSET = 18
INPUT_NAME = "image"
#: Output layout -> the output's name.
LAYOUTS = {"probability": "edges", "logit_blocks": "edge_logits"}
#: The metadata entry holding the file's own sha256 (see the module docstring), and the value
#: it is computed with.
DIGEST_KEY = "content_sha256"
DIGEST_UNSET = "0" * 64
#: The first version whose exports all carry the entry: one of it or later without the entry
#: has lost it (a damaged key name). The runtime's ``ppf_meam.dled`` reads exports by the same
#: rule (this package does not need the runtime installed, so it keeps its own copy).
DIGEST_SINCE = (0, 2, 0)


def _torch_export(net: EdgeNet, path: Path, opset: int, layout: str) -> None:
    if layout == "logit_blocks":
        # The same module with `block_logits` as its forward: the parameters keep their names
        # (load_onnx_net reads them back by name), which a wrapper module would prefix.
        net = copy.copy(net)
        net.forward = net.block_logits  # type: ignore[method-assign]
    s = net.stride
    x = torch.zeros(1, 1, 4 * s, 5 * s)
    h, w = torch.export.Dim("h_blocks", min=1), torch.export.Dim("w_blocks", min=1)
    shapes = {"x": {0: torch.export.Dim("batch", min=1), 2: s * h, 3: s * w}}
    # The exporter logs every pass (and missing optional torchvision ops) at INFO / WARNING.
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                net, (x,), os.fspath(path), input_names=[INPUT_NAME], output_names=[LAYOUTS[layout]], opset_version=opset,
                dynamic_shapes=shapes, dynamo=True, external_data=False, verbose=False,
            )
    finally:
        for q, lv in zip(quiet, levels):
            q.setLevel(lv)


def export_onnx(net: EdgeNet, out: str | os.PathLike[str], *, opset: int = DEFAULT_OPSET, metadata: dict[str, Any] | None = None, layout: str | None = None) -> Path:
    """Export ``net`` (moved to CPU, eval mode) to ``out`` atomically; returns the path.

    ``layout``: the output's, ``probability`` or ``logit_blocks`` (see the module docstring;
    default: ``logit_blocks`` for a net whose logits end in a depth-to-space, else
    ``probability``). ``metadata`` entries are added to ``metadata_props`` (values converted
    with ``str``)."""
    import onnx

    if opset < 17:
        raise ValueError(f"`opset` must be >= 17, got {opset}")
    if layout is None:
        layout = "logit_blocks" if net.out_block > 1 else "probability"
    if layout not in LAYOUTS:
        raise ValueError(f"`layout` must be one of {sorted(LAYOUTS)}, got {layout!r}")
    b = net.out_block if layout == "logit_blocks" else 1
    output_text = {
        "probability": "edges: (N, 1, H, W) float32 edge probability",
        "logit_blocks": f"edge_logits: (N, {b * b}, H / {b}, W / {b}) float32 logits before depth-to-space (mode CRD, block {b}); probability = sigmoid",
    }[layout]
    out = _output_file(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    net = net.cpu().eval()
    with atomic_target(out, name="out", leftovers=(".data",)) as tmp:  # torch may write external data beside it
        _torch_export(net, tmp, opset, layout)
        model = onnx.load(os.fspath(tmp))
        written = max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
        if written != opset:  # torch's exporter converts to the opsets it knows
            raise ValueError(f"`opset` {opset}: torch's exporter wrote opset {written} instead")
        if isinstance(net, CompactNet):
            _name_up_weights(model)
        props = {
            "variant": net.variant,
            "stride": str(net.stride),
            "net_config": json.dumps(net.config(), sort_keys=True),
            "threshold": f"{E_THRE:.6f}",
            "input": f"{INPUT_NAME}: (N, 1, H, W) float32 gray / 255, H and W multiples of stride",
            "output": output_text,
            "output_layout": layout,
            "output_block": str(b),
            "ground_truth": "cv2.Canny(well-lit gray, 50, 100), reused for darker shots",
            "producer": f"ppf-meam-train {__version__}",
            **{k: str(v) for k, v in (metadata or {}).items()},
        }
        del model.metadata_props[:]
        for k, v in props.items():
            model.metadata_props.add(key=k, value=v)
        model.producer_name = "ppf-meam-train"
        model.producer_version = __version__
        onnx.checker.check_model(model)
        tmp.write_bytes(_with_digest(model))
    logger.info("exported %s (%s, stride %d, opset %d): %.0f KB", out, net.variant, net.stride, opset, out.stat().st_size / 1024)
    return out


def _with_digest(model: Any) -> bytes:
    """The model's bytes with its ``content_sha256`` entry (set in ``model``, replaced if it
    has one)."""
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != DIGEST_KEY]
    del model.metadata_props[:]
    for k, v in [*kept, (DIGEST_KEY, DIGEST_UNSET)]:
        model.metadata_props.add(key=k, value=v)
    data = model.SerializeToString()
    if data.count(DIGEST_UNSET.encode()) != 1:  # 64 bytes of "0" in the weights: never seen, but then the digest would be ambiguous
        raise RuntimeError("cannot place the content digest: the model's bytes hold its placeholder elsewhere")
    return data.replace(DIGEST_UNSET.encode(), hashlib.sha256(data).hexdigest().encode())


def add_digest(path: str | os.PathLike[str]) -> Path:
    """Write the ``content_sha256`` entry into an exported model in place (atomically), its
    weights and other metadata unchanged: for a model exported before the entry existed, or
    one whose metadata was edited on purpose (which no longer matches its old entry)."""
    path = Path(path)
    model = _read_bytes(path)[1]
    with atomic_target(path) as tmp:
        tmp.write_bytes(_with_digest(model))
    return path


def _writes_digest(producer: object) -> bool:
    """Whether a ``producer`` entry names a version of this package that writes the digest (a
    version that does not read as numbers counts as damage, i.e. as one that does)."""
    name, _, version = str(producer or "").partition(" ")
    if name != "ppf-meam-train":
        return False
    try:
        return tuple(int(x) for x in version.split(".")) >= DIGEST_SINCE
    except ValueError:
        return True


def digest_problem(data: bytes, metadata: dict) -> str | None:
    """Why an exported file's bytes ``data`` fail their ``content_sha256`` (``metadata`` its
    entries), or None when they pass or the file is an export from before the entry."""
    digest = metadata.get(DIGEST_KEY)
    if digest is None:
        return "it has lost its content_sha256 entry" if _writes_digest(metadata.get("producer")) else None
    if not isinstance(digest, str):  # onnx gives bytes for a value that is not UTF-8
        return "its content_sha256 is not text"
    mark = digest.encode()
    if data.count(mark) != 1 or hashlib.sha256(data.replace(mark, DIGEST_UNSET.encode())).hexdigest() != digest:
        return "its bytes do not match the sha256 it was exported with (one edited on purpose is stamped again by ppf_meam_train.export.add_digest)"
    return None


def _read_bytes(path: str | os.PathLike[str]) -> tuple[bytes, Any]:
    """The bytes of the ONNX file in ``path`` and its ModelProto; ``ValueError`` naming the file
    when it is missing or does not parse."""
    import onnx

    file = _model_file(path)
    try:
        data = Path(file).read_bytes()
        return data, onnx.load_from_string(data)
    except Exception as e:  # onnx raises DecodeError, OSError, ... for a damaged file
        raise ValueError(f"cannot read ONNX model {path}: {e}") from e


def _checked_bytes(path: str | os.PathLike[str]) -> tuple[bytes, Any]:
    """``_read_bytes``, its ``content_sha256`` checked (:func:`digest_problem`):
    ``ValueError`` naming the file when it fails."""
    data, model = _read_bytes(path)
    problem = digest_problem(data, {p.key: p.value for p in model.metadata_props})
    if problem:
        raise ValueError(f"ONNX model {path} is damaged: {problem}")
    return data, model


def _name_up_weights(model: Any) -> None:
    """Give the compact net's folded up-step weights (the one ConvTranspose's) their name."""
    (node,) = [n for n in model.graph.node if n.op_type == "ConvTranspose"]
    (init,) = [t for t in model.graph.initializer if t.name == node.input[1]]
    init.name = node.input[1] = CompactNet.UP_TRANSPOSED


def _output_file(out: str | os.PathLike[str], source: str | os.PathLike[str] | None = None) -> Path:
    """``out`` as a file an export may replace, checked before the export (which takes a
    while): not a folder, not a device or pipe (the rename would put a file in its place), not
    the ``source`` it is exported from."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"output {out} is a folder: give the .onnx file to write")
    replaceable(out, "out")
    if source is not None and out.exists() and os.path.samefile(out, source):
        raise ValueError(f"output {out} is the model it is exported from: give another file")
    return out


def export_checkpoint(checkpoint: str | os.PathLike[str], out: str | os.PathLike[str], *, opset: int = DEFAULT_OPSET, extra: dict[str, Any] | None = None, layout: str | None = None) -> Path:
    """Export the network of a training checkpoint, with its training command and history
    (epochs, loss) in the metadata."""
    from .train import load_checkpoint

    _output_file(out, checkpoint)
    net, ckpt = load_checkpoint(checkpoint)
    cfg = ckpt.get("config", {})
    meta = {
        "training_command": ckpt.get("command") or "(not recorded)",
        "epochs": ckpt.get("epoch", ""),
        "loss": cfg.get("loss", ""),
        **(extra or {}),
    }
    return export_onnx(net, out, opset=opset, metadata=meta, layout=layout)


def reexport_onnx(source: str | os.PathLike[str], out: str | os.PathLike[str], *, opset: int = DEFAULT_OPSET, layout: str | None = None) -> Path:
    """Export the network of an exported model again (e.g. in another output ``layout``), with
    the same weights and the source's record of how it was trained (training command, epochs,
    data, ...) in the metadata."""
    _output_file(out, source)
    regenerated = {"variant", "stride", "net_config", "input", "output", "output_layout", "output_block", "producer", DIGEST_KEY}
    kept = {k: v for k, v in read_metadata(source).items() if k not in regenerated}
    return export_onnx(load_onnx_net(source), out, opset=opset, metadata=kept, layout=layout)


def _model_file(path: str | os.PathLike[str]) -> str:
    if not Path(path).is_file():
        raise ValueError(f"no ONNX model file {path}")
    return os.fspath(path)


def _load_model(path: str | os.PathLike[str]) -> Any:
    """The ONNX ModelProto in ``path``; ``ValueError`` naming the file when it is missing or damaged."""
    return _checked_bytes(path)[1]


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file as a dict."""
    return {p.key: p.value for p in _load_model(path).metadata_props}


def onnx_session(path: str | os.PathLike[str], *, threads: int = 1, sequential: bool = False, exported: bool = True) -> Any:
    """An onnxruntime CPU session of the model in ``path`` (``threads`` intra-op threads, one
    inter-op). ``ValueError`` naming the file when it is missing or no ONNX model, or, with
    ``exported``, not a model of this package (input ``image``, an output named by its layout)."""
    import onnxruntime as ort

    _checked_bytes(path)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if sequential:
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    try:
        # From the file, not its bytes: a model's external data is found beside it.
        sess = ort.InferenceSession(_model_file(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime's own InvalidProtobuf, Fail, ... (no ValueError / OSError)
        raise ValueError(f"cannot read ONNX model {path}: {e}") from e
    layout = sess.get_modelmeta().custom_metadata_map.get("output_layout", "probability")
    ins, outs = [i.name for i in sess.get_inputs()], [o.name for o in sess.get_outputs()]
    if exported and (ins != [INPUT_NAME] or LAYOUTS.get(layout) not in outs):
        raise ValueError(f"{path} is not a model exported by ppf-meam-train: its inputs are {ins} and outputs {outs}, an export's input is {INPUT_NAME!r}")
    return sess


def load_onnx_net(path: str | os.PathLike[str]) -> EdgeNet:
    """The network an exported model holds (eval mode, CPU): built from its ``net_config``
    metadata, its weights read from the initializers of the same names (the exporter keeps
    the parameters' names). The shipped default model is such a file: training can start
    from it (``TrainConfig.init``). Trained compact nets load; the exporter folds the paper
    variant's batch norm into its convolutions (and drops all-zero parameters), so those
    exports are refused with a ValueError: start from their checkpoint."""
    from onnx import numpy_helper

    from .nets import build_net

    model = _load_model(path)
    text = {p.key: p.value for p in model.metadata_props}.get("net_config")
    if text is None:
        raise ValueError(f"{path} has no `net_config` metadata: not a model exported by ppf-meam-train")
    try:
        cfg = json.loads(text)
        net = build_net(cfg.pop("variant"), **cfg)
    except (json.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: its `net_config` metadata {text!r} is not a network this version builds ({e})") from None
    weights = {t.name: torch.from_numpy(numpy_helper.to_array(t).copy()) for t in model.graph.initializer}
    if isinstance(net, CompactNet) and "up4.weight" not in weights and CompactNet.UP_TRANSPOSED in weights:
        weights["up4.weight"], weights["up4.bias"] = CompactNet.up_of_transposed(weights[CompactNet.UP_TRANSPOSED])
    state = {}
    for name, param in net.state_dict().items():
        if name not in weights:
            raise ValueError(
                f"{path} lacks the weights `{name}` of its network {net.config()}: the exporter folds some away (batch norm "
                "of the paper variant, parameters that are all zero); start from the training checkpoint (.pt) instead"
            )
        value = weights[name]
        if value.shape != param.shape:
            raise ValueError(f"{path}: weights `{name}` are {tuple(value.shape)}, its network needs {tuple(param.shape)}")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(f"{path}: weights `{name}` are not finite (exported from a run that diverged)")
        state[name] = value
    net.load_state_dict(state)
    return net.eval()


def probability_of(output: np.ndarray, metadata: dict[str, str]) -> np.ndarray:
    """The ``(N, 1, H, W)`` edge probability of a model's output, given its metadata (a
    ``logit_blocks`` output is unshuffled and put through the sigmoid)."""
    if metadata.get("output_layout", "probability") == "probability":
        return output
    b = int(metadata["output_block"])
    n, _, rows, cols = output.shape
    z = output.reshape(n, b, b, rows, cols).transpose(0, 3, 1, 4, 2).reshape(n, 1, rows * b, cols * b)
    return (0.5 + 0.5 * np.tanh(0.5 * z)).astype(np.float32)  # the sigmoid, without exp's overflow


def onnx_parity(net: EdgeNet, path: str | os.PathLike[str], *, shapes: tuple[tuple[int, int, int, int], ...] = ((1, 1, 64, 96), (2, 1, 40, 56)), seed: int = 0, threads: int = 1) -> float:
    """Largest absolute difference between torch and onnxruntime outputs on random inputs of
    the given shapes (each H, W a multiple of the stride): probabilities, or logits for a
    ``logit_blocks`` model."""
    sess = onnx_session(path, threads=threads)
    layout = sess.get_modelmeta().custom_metadata_map.get("output_layout", "probability")
    rng = np.random.default_rng(seed)
    net = net.cpu().eval()
    worst = 0.0
    for shape in shapes:
        x = rng.random(shape, dtype=np.float32)
        with torch.no_grad():
            ref = (net(torch.from_numpy(x)) if layout == "probability" else net.block_logits(torch.from_numpy(x))).numpy()
        got = sess.run([LAYOUTS[layout]], {INPUT_NAME: x})[0]
        if got.shape != ref.shape:
            raise AssertionError(f"onnxruntime output shape {got.shape} differs from torch {ref.shape}")
        diff = float(np.abs(got - ref).max())
        if np.isnan(diff):  # max() would drop it
            return diff
        worst = max(worst, diff)
    return worst
