"""The ``quantize`` step's typed options, beside the mechanism they configure.

The quantization modules read these (the preset, the calibration, the budget); the step
(``steps/quantize.py``) only orders the phases. Keeping the types here makes the imports run one
way, steps → quantization, as ModelOpt keeps its ``config.py`` beside its calibrators.
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..config_io import StepConfig
from ..finetune import FinetuneOptions


class AdaRoundConfig(BaseModel):
    """The ``quantize.adaround`` options."""

    model_config = ConfigDict(extra="forbid")
    iterations: int = Field(300, ge=10, description="optimisation steps per layer")
    frames: int = Field(
        8, ge=2, description="calibration frames (a quarter of them held out to measure)"
    )
    crop: tuple[int, int] | None = Field(
        (241, 385), description="crop of each frame the layers are fitted on (h, w); null: whole"
    )
    positions: int = Field(
        4096, ge=64, description="output positions per layer the rounding is fitted on"
    )
    lr: float = Field(0.01, gt=0, description="Adam's rate on the rounding variables")
    regularisation: float = Field(0.01, gt=0, description="λ of the round-to-0/1 regulariser")
    seed: int = 0


class CalibrationConfig(StepConfig):
    frames: int = Field(32, ge=1, description="how many calibration frames to use")
    split: str = Field("train", description="split to draw them from (never the eval split)")
    stratify: Literal["condition", "none"] = Field(
        "condition", description="condition: equal share per day/evening/night/rain/dusty/unpaved"
    )
    seed: int = 0
    method: Literal["minmax", "entropy", "percentile", "mse"] = Field(
        "minmax",
        description="mse: per tensor, the range whose int8 grid loses least on the calibration "
        "activations (searched in their histogram)",
    )
    percentile: float = Field(
        99.999, gt=0.0, le=100.0, description="kept range for method: percentile"
    )


class AccuracyConfig(StepConfig):
    max_miou_drop: float = Field(
        ge=0.0, description="allowed mIoU drop vs the float ONNX, in percentage points"
    )
    max_excluded: int = Field(20, ge=0, description="most nodes kept in float before giving up")
    split: str = Field(
        "val", description="split the fallback search is fitted on (never the eval split)"
    )
    frames: int | None = Field(
        None, ge=1, description="frames of that split measured on, spread over it (default: all)"
    )
    method: Literal["sqnr", "drop_one"] = Field(
        "sqnr", description="sqnr: rank by per-tensor SQNR; drop_one: measure each candidate"
    )
    batch: int = Field(2, ge=1, description="nodes kept in float per round")
    max_condition_drop: float | None = Field(
        None, ge=0.0, description="allowed mIoU drop of any one condition (day, rain, dusty…), pp"
    )
    min_pixel_agreement: float | None = Field(
        None, ge=0.0, le=1.0, description="least share of pixels labelled as the float model does"
    )
    min_condition_agreement: float | None = Field(
        None,
        ge=0.0,
        le=1.0,
        description="least pixel agreement of any one condition (rain, night…): an overall "
        "99.5 % can hide one condition well below it",
    )
    confidence: float | None = Field(
        None,
        gt=0.0,
        lt=1.0,
        description="e.g. 0.9: each bound must hold at the unfavourable end of the figure's "
        "interval at this confidence (paired bootstrap over sequences), not only at the point "
        "estimate; None: the point estimates decide",
    )
    min_sequences: int = Field(
        12, ge=1, description="fewer sequences on a split than this: a bold warning"
    )
    min_condition_frames: int = Field(
        10, ge=1, description="a condition with fewer frames on a split than this: a bold warning"
    )


class QuantizeConfig(StepConfig):
    calibration: CalibrationConfig = Field(
        default_factory=lambda: CalibrationConfig.model_validate({})
    )
    per_channel: bool = True
    weight_bits: Literal[7, 8] | None = Field(
        None,
        description="None: the target's default: 7 for onnxruntime/openvino on the CPU (exact on "
        "every x86-64: without VNNI onnxruntime's u8×s8 kernels saturate on 8-bit weights), "
        "8 for tensorrt (GPU int8 accumulates in 32 bits)",
    )
    activation_type: Literal["int8", "uint8"] | None = Field(
        None,
        description="None: the target's default: uint8 for onnxruntime/openvino (x86's U8S8 VNNI "
        "kernels, measured 2× faster than int8 activations on this CPU), int8 for tensorrt",
    )
    activation_symmetric: bool | None = Field(None, description="None: the target's default")
    weight_symmetric: bool | None = Field(None, description="None: the target's default")
    exclude: list[str] = Field(
        default_factory=list, description="node names or fnmatch patterns kept in float"
    )
    float_stem: bool | None = Field(
        None,
        description="keep convs reading ≤ 4 channels (the stem on the RGB image) in float. None: "
        "the target's default: yes for onnxruntime (its int8 kernel on 3 input channels took "
        "3.1 ms vs 1.6 ms float for CM3's stem on this CPU), no for tensorrt/openvino",
    )
    float_head: bool | None = Field(
        None,
        description="keep the classifier conv and what follows it (the upsample, ArgMax/Softmax) "
        "in float. None: the target's default: yes for onnxruntime/openvino (8-bit logits tie at "
        "class boundaries, and an 8-bit upsample rounds them again: CM3 on the built-in sample's "
        "50 val frames, AMD EPYC AVX2, agreement 99.39 % → 99.50 %), no for tensorrt",
    )
    target: Literal["onnxruntime", "tensorrt", "openvino"] = "onnxruntime"
    accuracy: AccuracyConfig | None = None
    equalize: bool = Field(False, description="cross-layer equalization before calibration")
    bias_correction: bool = Field(False, description="correct conv biases for weight rounding")
    adaround: AdaRoundConfig | None = Field(
        None,
        description="AdaRound: each weight rounded up or down by what its layer's output needs "
        "(layer by layer on calibration frames), instead of to the nearest step",
    )
    qat: FinetuneOptions | None = Field(
        None,
        description="quantization-aware fine-tuning after calibration (the finetune step's "
        "options): the int8 graph trained to reproduce the float graph, scales learned (LSQ)",
    )
    tensorrt_calibration_cache: bool = Field(
        False, description="also write a native TensorRT calibration.cache for the FP32 ONNX"
    )
    tensorrt_version: str = Field("8.6.1", description="TensorRT version named in the cache")

    @field_validator("tensorrt_version")
    @classmethod
    def _version(cls, value: str) -> str:
        if not re.fullmatch(r"\d+\.\d+\.\d+(\.\d+)?", value):
            raise ValueError(f"expected a TensorRT version such as 8.6.1, got {value!r}")
        return value

    @field_validator("qat")
    @classmethod
    def _qat_has_no_batchnorm(cls, value: FinetuneOptions | None) -> FinetuneOptions | None:
        if value is not None and value.recalibrate_bn:
            raise ValueError("recalibrate_bn: the graph quantized has no BatchNorm left (fused)")
        if value is not None and value.precision != "fp32":
            raise ValueError(
                "precision: QAT trains the int8 grid's rounding, which bf16 would blur"
            )
        return value

    @model_validator(mode="after")
    def _one_way_to_round(self) -> QuantizeConfig:
        if self.adaround is not None and self.qat is not None:
            raise ValueError(
                "adaround and qat: QAT trains the weights through nearest rounding, which would "
                "undo AdaRound's choices; use one"
            )
        return self

    @model_validator(mode="after")
    def _tensorrt_is_symmetric_int8(self) -> QuantizeConfig:
        if self.target == "tensorrt":
            if self.activation_type == "uint8":
                raise ValueError(
                    "target tensorrt needs activation_type int8 (no uint8 in TensorRT)"
                )
            if self.activation_symmetric is False or self.weight_symmetric is False:
                raise ValueError("target tensorrt needs symmetric quantization (zero points 0)")
        return self
