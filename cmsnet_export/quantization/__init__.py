"""Int8 quantization of an ONNX graph: the mechanisms behind the ``quantize`` recipe step.

One module per concern: ``calibration`` (which frames, the ranges), ``equalize`` and
``bias_correction`` (float-graph rewrites before rounding), ``float_islands`` (nodes kept in float
that must run in float). The step (``steps/quantize.py``) holds the recipe's config and the order.
"""

from .calibration import FrameReader, select_calibration_frames
from .equalize import equalize

__all__ = ["FrameReader", "equalize", "select_calibration_frames"]
