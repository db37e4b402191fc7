"""One int8 QDQ quantization of a prepared float graph, repeatable with other nodes kept in float.

The accuracy budget quantizes the same graph many times, each time with a few more nodes kept in
float: the ranges are measured once and reused, and each attempt re-applies the bias
corrections to the nodes still quantized (a node kept in float has no rounding to correct).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnx
from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.calibrate import save_tensors_data

from .bias_correction import apply_bias_corrections
from .calibration import CALIBRATION_METHODS, FrameReader, calibrate_in_chunks, range_calibrator
from .float_islands import keep_float_islands
from .presets import TargetPreset

if TYPE_CHECKING:
    from .config import QuantizeConfig


@dataclass
class QdqQuantizer:
    """Everything one quantization attempt needs, so the budget's search can repeat it."""

    model: onnx.ModelProto  # pre-processed (+ equalized) float graph
    corrections: dict[str, np.ndarray]
    reader: FrameReader
    preset: TargetPreset
    config: QuantizeConfig
    tmp: Path
    out: Path
    #: ``model`` as given, before bias corrections, AdaRound's rounding or QAT's training change
    #: it: the float network those methods are fitted to reproduce (a teacher with the
    #: corrected biases would make QAT match a network nobody exported)
    reference: onnx.ModelProto = field(init=False)

    def __post_init__(self) -> None:
        self.reference = self.model

    @property
    def ranges(self) -> Path:
        return self.tmp / "ranges.json"

    @property
    def float_input(self) -> Path:
        """The float graph the last attempt quantized (bias corrections applied): what the
        int8 graph's tensors are compared with."""
        return self.tmp / "float_input.onnx"

    def calibrate(self, source: Path) -> None:
        """Measure the activation ranges once, in onnxruntime's JSON calibration cache.

        Done here rather than inside ``quantize_static`` because ``quantize_static`` passes no
        histogram size to its calibrators, and onnxruntime's entropy default (128 bins for 128
        quantized bins) can only ever return the full min–max range. Every fallback round then
        reuses the file.
        """
        calibrator = range_calibrator(
            source,
            self.preset.op_types,
            self.tmp / "calibration_augmented.onnx",
            self.config.calibration,
        )
        mse = None
        if self.config.calibration.method == "mse":
            uint8 = self.preset.activation_type == QuantType.QUInt8
            mse = (0, 255, False) if uint8 else (-128, 127, self.preset.activation_symmetric)
            if mse[2]:
                mse = (-127, 127, True)  # onnxruntime's symmetric int8 range
        save_tensors_data(calibrate_in_chunks(calibrator, self.reader, mse), self.ranges)

    def quantize(self, excluded: list[str], out: Path | None = None) -> None:
        """Write ``out`` (default: the artefact's path): the graph in int8 QDQ but for the
        ``excluded`` nodes."""
        target = out or self.out
        source = self.float_input
        model = (
            apply_bias_corrections(self.model, self.corrections, skip=excluded)
            if self.corrections
            else self.model
        )
        onnx.save(model, str(source))
        if not self.ranges.exists():
            self.calibrate(source)
        self.reader.rewind()
        quantize_static(
            str(source),
            str(target),
            self.reader,
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=self.preset.op_types,
            per_channel=self.config.per_channel,
            reduce_range=self.preset.weight_grid.reduce_range,
            activation_type=self.preset.activation_type,
            weight_type=self.preset.weight_type,
            nodes_to_exclude=list(excluded),
            calibrate_method=CALIBRATION_METHODS[self.config.calibration.method],
            extra_options=self.preset.extra_options,
            calibration_cache_path=str(self.ranges),  # measured by calibrate()
        )
        self.reader.rewind()
        if self.config.target != "tensorrt":
            quantized = onnx.load(str(target))
            if keep_float_islands(quantized):
                onnx.save(quantized, str(target))
