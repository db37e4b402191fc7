"""How the libraries a run loads may talk on the terminal (the CLI and the benchmarks alike)."""

from __future__ import annotations

import logging

import onnxruntime


def quiet_onnxruntime() -> None:
    """ONNX Runtime warns about every unused initializer quantization leaves; keep errors only."""
    onnxruntime.set_default_logger_severity(3)


def warnings_as_lines() -> None:
    """Our own ``logging`` warnings as ``warning: …`` lines, like the CLI's ``error: …`` ones."""
    logging.basicConfig(format="warning: %(message)s", level=logging.WARNING)
