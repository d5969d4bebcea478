"""ppf-meam-train: training, evaluation and ONNX export of DLED edge networks for ppf-meam.

A separate project from the runtime package ``ppf_meam``, which never imports torch: the runtime
only loads the exported ONNX model with onnxruntime.
"""

__version__ = "0.2.0"
