"""Int8 quantization of an ONNX graph: the mechanisms behind the ``quantize`` recipe step.

One module per concern, in the order the step uses them:

- ``presets``: what each target runtime needs (the ``quantize_static`` arguments);
- ``calibration``: which frames calibrate, how they reach ONNX Runtime, the ranges;
- ``equalize``, ``bias_correction``: float-graph rewrites that make rounding cheaper;
- ``quantizer``: one QDQ attempt, repeatable with other nodes kept in float;
- ``float_islands``: nodes kept in float that must also run in float in ONNX Runtime;
- ``sensitivity``: per-tensor SQNR and the node ranking;
- ``budget``: the accuracy search, fitted on val and reported on the eval split;
- ``tensorrt``: TensorRT's calibration cache, dynamic ranges and trtexec shapes;
- ``qdq_graph``: facts about the graphs; ``notes``: what the step writes for its reader.

The step itself (``steps/quantize.py``) holds the recipe's config and the order of the phases;
nothing here imports the steps package at run time.
"""

from .calibration import FrameReader, select_calibration_frames
from .equalize import equalize
from .tensorrt import read_tensorrt_cache, write_tensorrt_cache

__all__ = [
    "FrameReader",
    "equalize",
    "read_tensorrt_cache",
    "select_calibration_frames",
    "write_tensorrt_cache",
]
