"""Kamino data: LabelMe reading, tree scanning and splits, the scene generator, the sample.

Everything a pipeline needs from data is importable from here; see the submodules for why each
piece works the way it does.
"""

from .kamino import (
    CONDITIONS,
    DEFAULT_SIZE,
    SPLITS,
    TERRAINS,
    Frame,
    KaminoSet,
    iter_frames,
    load_frame,
    load_frames,
    normalise,
    normalise_batch,
    scan_kamino,
    sequence_of,
    split_by_sequence,
    spread,
)
from .labelme import (
    CLASS_IDS,
    CLASSES,
    DEFAULT_LABEL_MAP,
    LabelmeFrame,
    read_labelme,
    read_shapes,
    render_label,
    render_order,
    strip_instance,
    write_labelme,
)
from .sample import SAMPLE_NOTICE, builtin_sample, resolve_data
from .synth import GENERATOR_VERSION, generate

__all__ = [
    "CLASSES",
    "CLASS_IDS",
    "CONDITIONS",
    "DEFAULT_LABEL_MAP",
    "DEFAULT_SIZE",
    "GENERATOR_VERSION",
    "SAMPLE_NOTICE",
    "SPLITS",
    "TERRAINS",
    "Frame",
    "KaminoSet",
    "LabelmeFrame",
    "builtin_sample",
    "generate",
    "iter_frames",
    "load_frame",
    "load_frames",
    "normalise",
    "normalise_batch",
    "read_labelme",
    "read_shapes",
    "render_label",
    "render_order",
    "resolve_data",
    "scan_kamino",
    "sequence_of",
    "split_by_sequence",
    "spread",
    "strip_instance",
    "write_labelme",
]
