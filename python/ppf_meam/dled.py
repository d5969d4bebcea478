"""DLED: the learned edge detector at run time (onnxruntime on the CPU, then Hilditch thinning).

The network (trained by ``training/``, exported to ONNX) maps a gray image / 255 to an edge
probability per pixel. Here the image is padded to the network's stride, the output cropped,
binarised at ``threshold`` (the paper's e_thre, 30 / 255) and thinned to one-pixel lines by the
8-connectivity Hilditch algorithm in the Rust core. Same interface as
:class:`~ppf_meam.estimator.CannyEdges`: ``DLED()(gray) -> bool edge map``.

A model's output comes in one of two layouts (its metadata ``output_layout``; see
``ppf_meam_train.export``): ``probability``, the (N, 1, H, W) map, or ``logit_blocks``, the
logits before the network's last depth-to-space, (N, b * b, H / b, W / b). The shipped model has
the second: the Rust core compares the blocks' logits with the threshold's logit and unshuffles
the bits in the same pass as the crop, which costs less than onnxruntime's full-resolution
DepthToSpace and Sigmoid over floats.

An export's metadata ``content_sha256`` is the sha256 of its file with that value written as 64
zeros: a file damaged after its export (a flipped byte in a weight changes the edges, not the
file's form) is refused when opened. Exports from before the entry have none and open unchecked;
the shipped network has one, and is refused without it.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.special import expit

from . import _core
from ._core import ModelFileError
from ._validate import InvalidInputError, as_threads, check_gray, flag, is_number

__all__ = ["DLED", "default_model_path", "thin_edges"]

logger = logging.getLogger(__name__)

#: The network shipped in the package (see ``models/dled_compact.md``, its model card).
DEFAULT_MODEL = "dled_compact.onnx"


def default_model_path() -> Path:
    """Path of the trained network that ships with the package."""
    return Path(str(resources.files("ppf_meam") / "models" / DEFAULT_MODEL))


def thin_edges(edges: np.ndarray) -> np.ndarray:
    """One-pixel-wide, 8-connected skeleton of a binary (H, W) map (Hilditch, 8-connectivity:
    diagonal lines survive). ``edges``: bool or uint8 (non-zero = edge). Returns bool."""
    return _core.thin_edges(edges)


class DLED:
    """Edge detection with the trained network.

    Parameters
    ----------
    model_path : path to an ONNX file from ``ppf-meam-train export`` (default: the shipped one)
    threshold : float
        e_thre: a pixel is an edge when the network's probability exceeds it (default 30 / 255).
    thin : bool
        Hilditch-thin the binarised map (default True, as the paper).
    num_threads : int or None
        onnxruntime intra-op threads (None: all cores). It shares the cores with the Rust
        core's pool, which runs after it, never at the same time (its threads do not spin
        after a run).
    """

    def __init__(self, model_path: str | os.PathLike[str] | None = None, *, threshold: float = 30 / 255, thin: bool = True, num_threads: int | None = None) -> None:
        if model_path is not None and not isinstance(model_path, (str, os.PathLike)):
            raise ModelFileError(f"`model_path` must be an ONNX file's path (str or os.PathLike), got {type(model_path).__name__}")
        path = Path(model_path) if model_path is not None else default_model_path()
        if not path.is_file():
            raise ModelFileError(f"`model_path`: no ONNX file at {path}")
        try:
            network = path.read_bytes()
        except OSError as e:
            raise ModelFileError(f"`model_path`: {path} cannot be read ({e.strerror or e})") from None
        self._open(network, path, shipped=model_path is None, threshold=threshold, thin=thin, num_threads=num_threads)

    def _open(self, network: bytes, path: Path, *, shipped: bool, threshold: float, thin: bool, num_threads: int | None) -> None:
        """Starts the onnxruntime session on the network's bytes (read once: a file changed
        or removed afterwards changes nothing) and checks the settings."""
        import onnxruntime as ort

        if not (is_number(threshold) and 0 < threshold < 1):
            raise InvalidInputError(f"`threshold` must lie in (0, 1), got {threshold!r}")
        opts = ort.SessionOptions()
        threads = as_threads(num_threads) or (os.cpu_count() or 1)
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # onnxruntime's threads spin for a while after a run by default (about 0.1 s of CPU on
        # a 2-core machine): time taken from the Rust core's pool, which runs right after.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self._session = ort.InferenceSession(network, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for damaged files
            raise ModelFileError(f"`model_path`: {path} is not a loadable ONNX model ({type(e).__name__}: {e})") from None
        try:
            meta = self._session.get_modelmeta().custom_metadata_map
        except UnicodeDecodeError:  # a damaged byte in a metadata key or value
            raise ModelFileError(f"`model_path`: {path} is damaged: its metadata is not text") from None
        # Before the graph's form: damage anywhere is reported as damage. The shipped network
        # has its digest: one that lacks it has lost it (a damaged key).
        problem = digest_problem(network, meta, required=shipped)
        if problem:
            raise ModelFileError(f"`model_path`: {path} is damaged: {problem}")
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1 or len(inputs[0].shape) != 4 or inputs[0].shape[1] != 1 or inputs[0].type != "tensor(float)":
            got = ", ".join(f"{i.name} {i.shape} {i.type}" for i in inputs)
            raise ModelFileError(f"`model_path`: {path} does not take one (N, 1, H, W) float image (its inputs: {got})")
        self._input, self._output = inputs[0].name, outputs[0].name
        # What ppf-meam-train's export writes: without it, how to pad the image and read the
        # output is a guess.
        if not str(meta.get("stride", "")).isdigit() or int(meta["stride"]) < 1:
            raise ModelFileError(f"`model_path`: {path} is not an edge network from `ppf-meam-train export` (no `stride` in its metadata)")
        self.stride = int(meta["stride"])
        self.variant = meta.get("variant", "unknown")
        layout = meta.get("output_layout", "probability")
        #: Pixels per side of the output's cells (1: the output is the probability map itself).
        self.output_block = int(meta.get("output_block", 1)) if layout == "logit_blocks" else 1
        if layout not in ("probability", "logit_blocks") or not 1 <= self.output_block <= self.stride or self.stride % self.output_block:
            raise ModelFileError(f"`model_path`: {path} has an output this version cannot read (layout {layout!r}, block {meta.get('output_block')!r}, stride {self.stride})")
        self.path = path
        self.threshold = float(threshold)
        self.thin = flag(thin, "thin")
        self.num_threads = threads
        # What a pickle remakes it from: the shipped model stays "the receiver's shipped model",
        # a custom one travels as its bytes (the receiver need not have the file), and None
        # threads stay "all of the receiver's cores".
        self._settings = {"threshold": threshold, "thin": thin, "num_threads": num_threads}
        self._network = None if shipped else network

    def __reduce__(self):
        # An onnxruntime session does not pickle: a pickled DLED starts a new one.
        if self._network is None:
            return (functools.partial(DLED, **self._settings), ())
        return (_dled_from_bytes, (self._network, str(self.path), self._settings))

    def __repr__(self) -> str:
        return f"DLED(variant={self.variant!r}, stride={self.stride}, threshold={self.threshold:.3f}, thin={self.thin}, path={str(self.path)!r})"

    def _run(self, gray: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The network's raw output (C, rows, cols) for a gray image padded to the stride, and
        the image's height and width."""
        check_gray(gray)
        # One pass from 8 bits (the same values as astype then / 255).
        x = np.divide(gray, np.float32(255.0), dtype=np.float32) if gray.dtype == np.uint8 else np.clip(gray.astype(np.float32), 0.0, 1.0)
        h, w = x.shape
        s = self.stride
        ph, pw = (-h) % s, (-w) % s
        if ph or pw:
            # Reflect so the border does not look like an edge to the network.
            x = np.pad(x, ((0, ph), (0, pw)), mode="reflect" if min(h, w) > max(ph, pw) else "edge")
        out = self._session.run([self._output], {self._input: x[None, None]})[0]
        b = self.output_block
        expected = (1, b * b, x.shape[0] // b, x.shape[1] // b)
        if out.shape != expected or out.dtype != np.float32:
            raise ModelFileError(f"`model_path`: {self.path} gave an output of shape {out.shape} ({out.dtype}), expected {expected} float32")
        return out[0], h, w

    def probability(self, gray: np.ndarray) -> np.ndarray:
        """The network's edge probability (H, W) float32 in [0, 1] for a gray image. Its last
        bits may differ with ``num_threads`` (onnxruntime splits the convolutions by thread
        count: up to 6e-6 in the logits at 3, 6 or 7 threads against 1): the edges compare it
        with the threshold, and a pixel would change only that close to it (none did on the
        simulated bins and 1,706 noisy copies of them)."""
        (out, h, w), b = self._run(gray), self.output_block
        if b > 1:  # unshuffle the cells (depth-to-space, mode CRD), then the sigmoid
            rows, cols = out.shape[1:]
            out = expit(out.reshape(b, b, rows, cols).transpose(2, 0, 3, 1).reshape(1, rows * b, cols * b))
        return np.ascontiguousarray(out[0, :h, :w], dtype=np.float32)

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        if self.output_block == 1:
            edges = self.probability(gray) > self.threshold
            return thin_edges(edges) if self.thin else edges
        out, h, w = self._run(gray)
        # The sigmoid is monotone: probability > threshold where the logit > logit(threshold).
        logit = float(np.log(self.threshold / (1.0 - self.threshold)))
        return _core.edges_from_blocks(out, self.output_block, logit, h, w, self.thin, self.num_threads)


#: The metadata entry holding an export's own sha256, and the value it is computed with.
DIGEST_KEY = "content_sha256"
DIGEST_UNSET = "0" * 64
#: The first ppf-meam-train version whose exports all carry the entry: an export of it or a
#: later one without the entry has lost it (a damaged key name), not predated it.
DIGEST_SINCE = (0, 2, 0)


def _writes_digest(producer: object) -> bool:
    """Whether the metadata's ``producer`` is a ppf-meam-train that writes the digest (a
    version that does not read as numbers is taken as damage, i.e. as one that does)."""
    name, _, version = str(producer or "").partition(" ")
    if name != "ppf-meam-train":
        return False
    try:
        return tuple(int(x) for x in version.split(".")) >= DIGEST_SINCE
    except ValueError:
        return True


def digest_problem(network: bytes, metadata: dict, *, required: bool = False) -> str | None:
    """Why the ONNX file whose bytes are ``network`` fails its ``content_sha256`` (see the
    module docstring), or None when it passes or is an export from before the entry. The entry
    is ``required`` of the shipped network and of every export whose producer writes it."""
    digest = metadata.get(DIGEST_KEY)
    if digest is None:
        return "it has lost its content_sha256 entry" if required or _writes_digest(metadata.get("producer")) else None
    if not isinstance(digest, str):  # onnx gives bytes for a value that is not UTF-8
        return "its content_sha256 is not text"
    mark = digest.encode()
    if network.count(mark) != 1 or hashlib.sha256(network.replace(mark, DIGEST_UNSET.encode())).hexdigest() != digest:
        return "its bytes do not match the sha256 it was exported with (one edited on purpose is stamped again by ppf_meam_train.export.add_digest)"
    return None


def _dled_from_bytes(network: bytes, path: str, settings: dict) -> DLED:
    """A pickled custom DLED: its network from the bytes it carried, ``path`` kept as where it
    was read from."""
    dled = DLED.__new__(DLED)
    dled._open(network, Path(path), shipped=False, **settings)
    return dled
