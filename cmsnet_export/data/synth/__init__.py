"""The Kamino-format scene generator (see :mod:`.render` until it is split by concern)."""

from cmsnet_export.data.synth.render import (
    GENERATOR_NAME,
    GENERATOR_VERSION,
    MIN_EVAL_FRAMES,
    generate,
    read_generator_meta,
)
from cmsnet_export.data.synth.render import _plan as _plan  # tests read the plan directly

__all__ = [
    "GENERATOR_NAME",
    "GENERATOR_VERSION",
    "MIN_EVAL_FRAMES",
    "generate",
    "read_generator_meta",
]
