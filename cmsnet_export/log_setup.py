"""How the libraries a run loads may talk on the terminal (the CLI and the benchmarks alike)."""

from __future__ import annotations

import logging

import onnxruntime
from rich.text import Text


def print_plain(message: str) -> None:
    """The API's default log: the steps write rich markup for the CLI's console, which a plain
    ``print`` would show as ``[bold yellow]…`` brackets."""
    print(Text.from_markup(message).plain, flush=True)


def quiet_onnxruntime() -> None:
    """ONNX Runtime warns about every unused initializer quantization leaves; keep errors only."""
    onnxruntime.set_default_logger_severity(3)


def warnings_as_lines() -> None:
    """Our own ``logging`` warnings as ``warning: …`` lines, like the CLI's ``error: …`` ones."""
    logging.basicConfig(format="warning: %(message)s", level=logging.WARNING)
