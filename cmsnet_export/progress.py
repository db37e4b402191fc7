"""Progress bars for long phases (training, calibration, evaluation, timing)."""

from __future__ import annotations

import os

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True)


def progress_bar(disable: bool = False) -> Progress:
    """A bar with an ``info`` field for running numbers (loss, mIoU); silent under CMSNET_QUIET."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=console,
        disable=disable or bool(os.environ.get("CMSNET_QUIET")),
        transient=False,
    )
