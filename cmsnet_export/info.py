"""What ``cmsnet-export info`` reports about an arrangement: counts, MACs and the layer table."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from .models import arrangement, build, count_params, count_params_keras, layer_table


def describe(
    name: str, num_classes: int = 10, input_size: tuple[int, int] = (483, 769)
) -> dict[str, Any]:
    config = arrangement(name, num_classes=num_classes, input_size=input_size)
    model = build(config)
    layers = layer_table(model, input_size)
    return {
        "arrangement": config.name,
        "backbone": config.backbone,
        "params": count_params(model),
        "params_keras": count_params_keras(model),
        "macs": sum(row.macs for row in layers),
        "output_stride": config.output_stride,
        "pyramid": config.pyramid,
        "shortcut": config.shortcut,
        "num_classes": num_classes,
        "input_size": list(input_size),
        "layers": [asdict(row) for row in layers],
    }
