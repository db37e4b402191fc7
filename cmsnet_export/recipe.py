"""The recipe: a typed schema, YAML loading with file/key-path errors, and a JSON Schema.

Steps are written as one-key mappings (``- fuse_bn: {}``) and run in the order written; the
loader checks that torch-level steps precede the single ``export`` and ONNX-level steps follow it.
Relative paths are resolved against the recipe file's folder, and the recipe name becomes the
output folder's name, so it may not contain path separators. A ``target:`` (a row of the targets
table, ``cmsnet_export/deploy/targets.yaml``) refuses a precision its hardware cannot run fast and
sets what the steps must produce for it (opset, batch, graph form, quantization preset, cache).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from .bench import StopRule
from .config_io import format_validation_error, read_yaml, validate
from .deploy.targets import Target, targets
from .errors import RecipeError
from .steps import STEPS
from .steps.base import StepConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModelRef(_Strict):
    checkpoint: Path | None = Field(None, description="a safetensors checkpoint")
    keras_weights: Path | None = Field(
        None, description="Keras weights (.h5, .weights.h5, .keras), imported as import-keras does"
    )
    arrangement: str | None = Field(
        None, description="expected arrangement, e.g. CM3; checked (needed with keras_weights)"
    )
    num_classes: int | None = Field(
        None, ge=2, description="keras_weights only: expected classes (the file says)"
    )
    input_size: tuple[int, int] | None = Field(
        None, description="keras_weights only: HxW the network runs at (default 483x769)"
    )
    allow_legacy_checkpoint: bool = Field(
        False, description="read a .pt/.pth with torch.load(weights_only=True)"
    )

    @model_validator(mode="after")
    def _one_source(self) -> ModelRef:
        if (self.checkpoint is None) == (self.keras_weights is None):
            raise ValueError("give exactly one of checkpoint and keras_weights")
        if self.keras_weights is not None and self.arrangement is None:
            raise ValueError("keras_weights needs arrangement (the file does not say which)")
        if self.checkpoint is not None and (self.num_classes or self.input_size):
            raise ValueError(
                "num_classes and input_size belong to keras_weights (a checkpoint records them)"
            )
        return self

    @property
    def source(self) -> Path:
        """The file the weights come from."""
        source = self.checkpoint or self.keras_weights
        assert source is not None
        return source


class DataRef(_Strict):
    root: Path | None = Field(None, description="Kamino root; none = built-in generated sample")
    eval_split: str = "test"
    eval_frames: int | None = Field(None, ge=1, description="use at most this many eval frames")
    strict: bool = Field(False, description="a corrupt frame is an error instead of a warning")
    sample_frames: int = Field(
        360,
        ge=1,
        description="frames of the built-in sample (val and test: ≥ 10 frames and ≥ 3 "
        "sequences of each condition)",
    )
    sample_seed: int = Field(1, description="1: not the seed the shipped checkpoints trained on")


class LatencyConfig(_Strict):
    iterations: int = Field(
        500,
        ge=1,
        description="timed runs of each at batch 1, at most (exactly, with stop: null; the thesis "
        "used 500)",
    )
    iterations_batched: int | None = Field(
        None, ge=1, description="the same at batch sizes > 1 (default: iterations)"
    )
    stop: StopRule | None = Field(
        StopRule(),
        description="stop once the speedup's interval is this tight (docs/timing.md); null: "
        "time exactly iterations runs",
    )
    warmup: int = Field(20, ge=0)
    batches: list[int] = Field(default_factory=lambda: [1, 4], min_length=1)
    threads: int = Field(2, ge=1)
    providers: list[str] | None = Field(None, description="ONNX Runtime execution providers")


class IntervalsConfig(_Strict):
    """The accuracy figures' intervals: a paired bootstrap over sequences (docs/accuracy.md)."""

    confidence: float = Field(0.9, gt=0.0, lt=1.0, description="two-sided, e.g. 0.9: 5–95 %")
    resamples: int = Field(2000, ge=1000, description="bootstrap resamples")
    seed: int = Field(0, description="seed of the resample draw")


class ReportConfig(_Strict):
    latency: LatencyConfig = LatencyConfig()
    examples: int = Field(4, ge=0, description="example frames in report.html")
    intervals: IntervalsConfig = IntervalsConfig()


class Step(_Strict):
    name: str
    config: StepConfig


class Recipe(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=100)
    description: str = ""
    model: ModelRef
    data: DataRef = DataRef()
    target: str | None = Field(
        None,
        description="deployment target (cmsnet_export/deploy/targets.yaml): "
        + ", ".join(targets()),
    )
    steps: list[Step]
    report: ReportConfig = ReportConfig()
    seed: int = 0


def _parse_steps(raw: Any, path: Path) -> list[Step]:
    if not isinstance(raw, list) or not raw:
        raise RecipeError("steps: expected a non-empty list of steps", path)
    steps: list[Step] = []
    for i, item in enumerate(raw):
        where = f"steps.{i}"
        if not isinstance(item, dict) or len(item) != 1:
            raise RecipeError(
                f"{where}: expected a one-key mapping such as '- fuse_bn: {{}}'", path
            )
        ((name, body),) = item.items()
        if name not in STEPS:
            raise RecipeError(
                f"{where}: unknown step {name!r}; known steps: {', '.join(STEPS)}", path
            )
        try:
            config = STEPS[name].config.model_validate(body or {})
        except ValidationError as exc:
            detail = format_validation_error(exc).replace("; ", f"; {where}.{name}.")
            raise RecipeError(f"{where}.{name}.{detail}", path) from None
        steps.append(Step(name=name, config=config))
    _check_order(steps, path)
    return steps


def _check_order(steps: list[Step], path: Path) -> None:
    exports = [i for i, s in enumerate(steps) if s.name == "export"]
    if len(exports) != 1:
        raise RecipeError(f"steps: exactly one 'export' step is needed, found {len(exports)}", path)
    (at,) = exports
    tuned = [i for i, s in enumerate(steps) if s.name == "finetune"]
    if tuned and not any(s.config.lossy for s in steps[: tuned[0]]):
        raise RecipeError(
            f"steps.{tuned[0]}: 'finetune' needs a lossy step before it (prune, remove of "
            "residual_blocks or pyramid_branches, output_stride); after exact steps the network "
            "already equals its teacher",
            path,
        )
    laid_out = [i for i, s in enumerate(steps) if s.name == "head_layout"]
    if laid_out and laid_out[0] != len(steps) - 1:
        raise RecipeError(
            f"steps.{laid_out[0]}: 'head_layout' rewrites the final graph's head and must be the "
            "last step (quantize and fp16 work on the graph as exported)",
            path,
        )
    for i, step in enumerate(steps):
        level = STEPS[step.name].level
        if level == "torch" and i > at:
            raise RecipeError(
                f"steps.{i}: '{step.name}' works on the PyTorch model and must come before 'export'",
                path,
            )
        if level == "onnx" and i < at:
            raise RecipeError(
                f"steps.{i}: '{step.name}' works on the ONNX graph and must come after 'export'",
                path,
            )


def recipe_precision(steps: list[Step]) -> str:
    """The precision the steps produce: int8 with ``quantize``, fp16 with ``fp16``, else fp32."""
    names = {s.name for s in steps}
    return "int8" if "quantize" in names else "fp16" if "fp16" in names else "fp32"


def _set(step: Step, where: str, key: str, value: Any, target: Target, why: str) -> Step:
    """``step.config.key = value`` as the target needs it (revalidated); a different value
    written in the recipe is an error naming the key."""
    config = step.config
    if key in config.model_fields_set and getattr(config, key) != value:
        raise ValueError(
            f"{where}.{step.name}.{key}: {getattr(config, key)!r} contradicts target "
            f"{target.name}, which needs {value!r} ({why}); leave it out, the target sets it"
        )
    fields = {**config.model_dump(exclude_unset=True), key: value}
    try:
        return Step(name=step.name, config=type(config).model_validate(fields))
    except ValidationError as exc:
        detail = format_validation_error(exc)
        raise ValueError(f"{where}.{step.name}: with target {target.name}: {detail}") from None


#: quantize options that change the Q/DQ stand-in but not what an implicit-INT8 board builds
#: (the FP32 graph + the cache: TensorRT picks each layer's precision itself), with their default
_STAND_IN_ONLY: dict[str, Any] = {
    "accuracy": None,
    "exclude": [],
    "float_stem": None,
    "float_head": None,
    "equalize": False,
    "bias_correction": False,
}


def _implicit_int8_as_deployed(step: Step, where: str, target: Target) -> None:
    """With implicit INT8 the Q/DQ graph only stands in for the board's engine: options that
    would make it compute another network than the FP32 graph + cache are refused. A layer
    program's builder loads the biases from its weights file, so bias correction reaches it."""
    if target.layer_program:
        for key in ("adaround", "qat", "weight_bits"):
            if getattr(step.config, key) is not None:
                raise ValueError(
                    f"{where}.quantize.{key}: target {target.name} builds from the layer program, "
                    "whose builder loads FP32 weights and quantizes them itself (8 bits, "
                    f"symmetric): {key} would change only the stand-in; remove it"
                )
    for key, default in _STAND_IN_ONLY.items():
        if key == "bias_correction" and target.layer_program:
            continue
        value = getattr(step.config, key)
        if value != default and not (key in ("float_stem", "float_head") and value is False):
            raise ValueError(
                f"{where}.quantize.{key}: target {target.name} builds INT8 implicitly from the "
                "FP32 graph and the calibration cache (TensorRT picks each layer's precision), so "
                f"{key} would change only the measured stand-in, not the board's engine; remove it"
            )


def _apply_target(steps: list[Step], name: str) -> list[Step]:
    """Refuse a precision the target cannot run fast; set what the steps must produce for it.
    Raises ValueError with the one line to show."""
    table = targets()
    if name not in table:
        raise ValueError(f"target: unknown target {name!r}; known: {', '.join(table)}")
    target = table[name]
    refusal = target.refusal(recipe_precision(steps))  # type: ignore[arg-type]
    if refusal:
        raise ValueError(f"target: {refusal}")
    legacy = target.graph_form == "legacy"
    out = []
    for i, step in enumerate(steps):
        where = f"steps.{i}"
        if step.name == "export":
            step = _set(step, where, "opset", target.opset, target, "its parser's opset")
            if target.static_batch:
                step = _set(step, where, "dynamic_batch", False, target, "a static batch")
            if legacy:
                why = "TensorRT 5 has no uint8 tensors and no Cast to integers"
                step = _set(step, where, "input", "float_nchw", target, why)
                step = _set(step, where, "labels", "int64", target, why)
        elif step.name == "quantize" and target.int8 is not None:
            step = _set(step, where, "target", target.int8.preset, target, "its preset")
            if (
                target.tensorrt is not None
                and "tensorrt_version" not in step.config.model_fields_set
            ):
                version = target.tensorrt.version
                step = _set(step, where, "tensorrt_version", version, target, "its TensorRT")
            if target.implicit_int8:
                why = "its INT8 is the FP32 graph + a calibration cache"
                step = _set(step, where, "tensorrt_calibration_cache", True, target, why)
                _implicit_int8_as_deployed(step, where, target)
        out.append(step)
    return out


def _legacy_opset_needs_target(steps: list[Step], target: str | None, path: Path) -> None:
    """An opset below 13 is the legacy graph form of a TensorRT 5 target, and only that."""
    legacy = target is not None and targets()[target].graph_form == "legacy"
    for i, step in enumerate(steps):
        opset = getattr(step.config, "opset", None)
        if step.name == "export" and opset is not None and opset < 13 and not legacy:
            raise RecipeError(
                f"steps.{i}.export.opset: {opset} is below 13, which only TensorRT 5's legacy "
                "graph form uses: name its target (target: drive-px2-dgpu or drive-px2-igpu)",
                path,
            )


def _resolve(value: Path | None, base: Path) -> Path | None:
    if value is None or value.is_absolute():
        return value
    return (base / value).resolve()


def load_recipe(path: str | Path) -> tuple[Recipe, str]:
    """Load and validate a recipe; returns it (paths resolved) and the file's sha256."""
    path = Path(path)
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        validate(raw, Recipe, path)  # raises the right message for empty/non-mapping files
        raise RecipeError("a recipe is a YAML mapping", path)
    steps = _parse_steps(raw.get("steps"), path)
    if raw.get("target") is not None:
        if not isinstance(raw["target"], str):
            raise RecipeError("target: expected a target name such as drive-px2-dgpu", path)
        try:
            steps = _apply_target(steps, raw["target"])
        except ValueError as exc:  # one line naming the key
            raise RecipeError(str(exc), path) from None
    _legacy_opset_needs_target(steps, raw.get("target"), path)
    recipe = validate({**raw, "steps": []}, Recipe, path).model_copy(update={"steps": steps})
    base = path.resolve().parent
    recipe.model.checkpoint = _resolve(recipe.model.checkpoint, base)
    recipe.model.keras_weights = _resolve(recipe.model.keras_weights, base)
    recipe.data.root = _resolve(recipe.data.root, base)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return recipe, digest


def recipe_as_dict(recipe: Recipe) -> dict[str, Any]:
    """The recipe as resolved, steps back in their one-key YAML form."""
    out = recipe.model_dump(mode="json", exclude={"steps"})
    out["steps"] = [{s.name: s.config.model_dump(mode="json")} for s in recipe.steps]
    return out


def json_schema() -> dict[str, Any]:
    """A JSON Schema of recipes for editors (steps as a union of one-key objects)."""
    items = [
        create_model(  # type: ignore[call-overload]  # the stubs cannot type **{step: field}
            f"{name}_step", __config__=ConfigDict(extra="forbid"), **{name: (spec.config, ...)}
        )
        for name, spec in STEPS.items()
    ]
    union: Any = items[0]
    for item in items[1:]:
        union = union | item
    schema_model = create_model(
        "Recipe",
        __base__=Recipe,
        steps=(list[union], ...),  # type: ignore[valid-type]
    )
    return schema_model.model_json_schema()
