"""What an artefact says about itself: the ``cmsnet.*`` entries of its ONNX ``metadata_props``.

A deployment engineer may get ``model.int8.onnx`` and nothing else, so the file itself must say
how to feed it (layout, dtype, normalisation), what comes out (labels, logits or probabilities,
at which stride) and what each label means (class names and the colours the report draws them
in), plus where it came from (recipe, checkpoint, calibration, package version). Each top-level
field of :class:`ArtefactMetadata` is one ``cmsnet.<field>`` entry holding JSON, so Netron shows
them one per line and a reader with nothing but ``json`` and ``onnxruntime.get_modelmeta()``
(examples/deploy_onnxruntime.py, bench.py on a target) can parse them.

Writing replaces every other entry: the tools' own bookkeeping (onnxsim's removed-node lists,
the quantizer's ``onnx.quant.pre_process``) says nothing a runtime needs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import onnx
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import CmsnetError

PREFIX = "cmsnet."
#: How a float input is normalised (the CMSNet convention) and how a uint8 graph says it does it.
FLOAT_NORMALISATION = "x / 127.5 - 1"
IN_GRAPH = "in the graph"
InputFormat = Literal["float_nchw", "uint8_nhwc"]
#: What to pass when an ONNX file has no metadata (the CLI's options of the same names).
OPTIONS_HINT = (
    "pass --input-format float_nchw (float32 NCHW, x / 127.5 - 1) or uint8_nhwc (RGB bytes, "
    "normalised in the graph), and --classes NAME,NAME,… unless it predicts Kamino's 10 classes"
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InputSpec(_Strict):
    name: str = "image"
    layout: Literal["NCHW", "NHWC"]
    dtype: Literal["float32", "uint8"]
    channels: Literal["RGB"] = "RGB"
    normalisation: Literal["x / 127.5 - 1", "in the graph"]
    height: int | None = None
    width: int | None = None

    @classmethod
    def of(cls, kind: InputFormat, **fields: object) -> InputSpec:
        """The spec of an export's ``input:`` choice (the recipe's own vocabulary)."""
        if kind == "uint8_nhwc":
            return cls(layout="NHWC", dtype="uint8", normalisation=IN_GRAPH, **fields)  # type: ignore[arg-type]
        return cls(layout="NCHW", dtype="float32", normalisation=FLOAT_NORMALISATION, **fields)  # type: ignore[arg-type]

    @property
    def size(self) -> tuple[int, int] | None:
        return (self.height, self.width) if self.height and self.width else None


class OutputSpec(_Strict):
    name: str
    kind: Literal["labels", "logits", "probabilities"]
    dtype: str
    #: 1: at the input resolution; 8 or 16: ``final_upsample: low_res`` (upsample the logits)
    stride: int = 1


class ClassSpec(_Strict):
    name: str
    colour: tuple[int, int, int]


class Calibration(_Strict):
    method: str
    frames: int
    split: str


class Recipe(_Strict):
    name: str
    sha256: str


class Isa(_Strict):
    """A CPU's int8-relevant instruction sets (``bench.cpu_isa``)."""

    cpu: str | None = None
    isa_class: str
    flags: list[str] = []


class Int8Arithmetic(_Strict):
    """How an int8 artefact's integer arithmetic relates to the CPU it runs on.

    ``exact_on`` is ``any`` when no x86-64 CPU can saturate on it (7-bit weights, or int8
    activations as TensorRT's: only uint8×int8 pairs are summed in 16 bits), ``vnni`` when only
    CPUs with 32-bit int8 accumulation (VNNI, AMX) compute the graph as written (uint8
    activations with 8-bit weights). ``built_on`` is where it was calibrated, budgeted
    and measured; ``exact_there`` what :mod:`quantization.exactness` found on that CPU.
    """

    weight_bits: int
    activation_type: Literal["uint8", "int8"]
    exact_on: Literal["any", "vnni"]
    built_on: Isa
    exact_there: bool | None = None


class Source(_Strict):
    """The file a checkpoint was imported from (e.g. a Keras HDF5), from its sidecar."""

    path: str
    sha256: str
    format: str | None = None


class Checkpoint(_Strict):
    sha256: str
    source: Source | None = None


class ArtefactMetadata(_Strict):
    format_version: int = 1
    arrangement: str | None
    classes: list[ClassSpec]
    input: InputSpec
    output: OutputSpec
    precision: Literal["fp32", "int8", "fp16"] | None = "fp32"
    target: str | None = None
    calibration: Calibration | None = None
    int8: Int8Arithmetic | None = None
    recipe: Recipe | None = None
    checkpoint: Checkpoint | None = None
    package_version: str | None = None

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]


def class_specs(names: Sequence[str]) -> list[ClassSpec]:
    """Class names with the report's colours (white past the palette, as the report draws them)."""
    from .render import PALETTE

    colours = [(int(r), int(g), int(b)) for r, g, b in PALETTE]
    return [
        ClassSpec(name=n, colour=colours[i] if i < len(colours) else (255, 255, 255))
        for i, n in enumerate(names)
    ]


def package_version() -> str:
    from . import __version__

    return __version__


# --------------------------------------------------------------------------- write / read


def set_metadata(model: onnx.ModelProto, metadata: ArtefactMetadata) -> None:
    """Replace every ``metadata_props`` entry of ``model`` by ``metadata``'s fields."""
    del model.metadata_props[:]
    for key, value in metadata.model_dump(mode="json").items():
        entry = model.metadata_props.add()
        entry.key, entry.value = PREFIX + key, json.dumps(value)


def update_metadata(model: onnx.ModelProto, **changes: object) -> ArtefactMetadata:
    """Change some fields of ``model``'s metadata (validated) and drop any other tool's entries."""
    current = metadata_of(model)
    if current is None:
        raise CmsnetError(f"the graph carries no cmsnet metadata to update ({', '.join(changes)})")
    updated = ArtefactMetadata.model_validate({**current.model_dump(), **changes})
    set_metadata(model, updated)
    return updated


def update_file(path: Path, **changes: object) -> ArtefactMetadata:
    model = onnx.load(str(path))
    updated = update_metadata(model, **changes)
    onnx.save(model, str(path))
    return updated


def _parse(entries: dict[str, str], where: str | Path) -> ArtefactMetadata | None:
    fields = {k[len(PREFIX) :]: v for k, v in entries.items() if k.startswith(PREFIX)}
    if not fields:
        return None
    try:
        return ArtefactMetadata.model_validate({k: json.loads(v) for k, v in fields.items()})
    except (ValueError, ValidationError) as exc:
        first = str(exc).splitlines()[0]
        raise CmsnetError(f"its cmsnet metadata does not validate: {first}", where) from None


def metadata_of(model: onnx.ModelProto, where: str | Path = "graph") -> ArtefactMetadata | None:
    return _parse({p.key: p.value for p in model.metadata_props}, where)


def read_metadata(path: str | Path) -> ArtefactMetadata | None:
    """The artefact's metadata, or ``None`` for an ONNX file cmsnet-export did not write."""
    path = Path(path)
    if not path.is_file():
        raise CmsnetError("ONNX file not found", path)
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf's DecodeError and friends
        raise CmsnetError(f"not a readable ONNX file ({type(exc).__name__})", path) from None
    return metadata_of(model, path)


def resolve_metadata(
    path: str | Path,
    input_format: InputFormat | None = None,
    classes: Sequence[str] | None = None,
) -> ArtefactMetadata:
    """The metadata an artefact carries, or one built from the user's options for a bare ONNX.

    Options never override an artefact's own metadata (a wrong ``--input-format`` would
    silently give wrong labels); they only stand in for metadata that is missing.
    """
    found = read_metadata(path)
    if found is not None:
        return found
    if input_format is None:
        raise CmsnetError(f"the ONNX file carries no cmsnet-export metadata; {OPTIONS_HINT}", path)
    from .data.labelme import CLASSES

    graph = onnx.load(str(path), load_external_data=False)
    out = graph.graph.output[0]
    elem = out.type.tensor_type.elem_type
    dtype = str(np.dtype(onnx.helper.tensor_dtype_to_np_dtype(elem)))
    return ArtefactMetadata(
        arrangement=None,
        classes=class_specs(list(classes) if classes else list(CLASSES)),
        input=InputSpec.of(input_format, name=graph.graph.input[0].name),
        output=OutputSpec(
            name=out.name, kind="labels" if "int" in dtype else "logits", dtype=dtype
        ),
        precision=None,
    )


def parse_classes(text: str | None) -> list[str] | None:
    """``--classes background,road,…`` → names (``None`` when not given)."""
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CmsnetError(f"--classes: expected comma-separated class names, got {text!r}")
    return names


# --------------------------------------------------------------------------- the one input path


def input_size(spec: InputSpec, graph_shape: Sequence[object]) -> tuple[int, int] | None:
    """The H×W frames must have for this input: what the metadata records, else the graph
    input's static dimensions read in the spec's layout; ``None`` when neither says (symbolic
    H×W). The runtime wrappers read the size here, so an NHWC graph's H×W is never read at
    NCHW positions."""
    if spec.size:
        return spec.size
    dims = graph_shape[1:3] if spec.layout == "NHWC" else graph_shape[2:4]
    if len(dims) == 2 and isinstance(dims[0], int) and isinstance(dims[1], int):
        return dims[0], dims[1]
    return None


def prepare_input(frames: np.ndarray, spec: InputSpec) -> np.ndarray:
    """Camera frames (N×H×W×3 uint8 RGB) → what the artefact's input takes, as its metadata says.

    A uint8 NHWC graph normalises itself, so it gets the bytes as they are; a float graph gets
    the CMSNet normalisation (x / 127.5 − 1, NCHW). Every runtime wrapper, calibration and
    ``predict`` come through here, so a graph is never fed two different ways.
    """
    x = np.asarray(frames)
    if x.ndim != 4 or x.shape[3] != 3:
        raise CmsnetError(f"expected N×H×W×3 camera frames, got shape {x.shape}")
    if spec.normalisation == FLOAT_NORMALISATION:
        x = x.astype(np.float32) / 127.5 - 1.0
    if spec.layout == "NCHW":
        x = x.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(x, dtype=np.dtype(spec.dtype))
