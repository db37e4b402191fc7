"""AdaRound (Nagel et al. 2020): each int8 weight rounded up or down by what its layer's output
needs, not to the nearest step.

Nearest rounding minimises each weight's own error; a layer's output error depends on how the
errors of all its weights combine over real inputs. AdaRound learns, layer by layer in graph
order, a soft choice between rounding each weight down and up that minimises the layer's output
error on calibration frames, pushed to a hard 0/1 by an annealed regulariser. The reconstruction
is asymmetric: the layer's input comes from the int8 network (the replay of :mod:`.qdq_torch`,
with the calibrated activation ranges and nearest rounding elsewhere), its target is the float
network's output of that layer, so each layer also absorbs the int8 errors of the ones before
it. All layers' inputs and targets are captured in one pass of each network (the layers are then
rounded independently): one pass per layer, as the paper's sequential variant needs, costs the
network's depth in full passes.

Why by hand: the library that implements it (AIMET: ``aimet-onnx``/``aimet-torch`` 2.42) needs
torch 2.14 with torchvision and CUDA wheels, which this project's pinned CPU torch 2.13 cannot sit
beside; NNCF and ONNX Runtime have no AdaRound. The rounding lives only in the weights: each
weight is written back as ``scale × q`` on the preset's grid, and the element that sets a
channel's scale keeps its nearest rounding, so onnxruntime's quantizer recomputes the same scale
and stores exactly the chosen integers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import numpy_helper

from ..progress import progress_bar
from .config import AdaRoundConfig
from .qdq_torch import QdqNetwork, replay
from .quantizer import QdqQuantizer

#: The rectified sigmoid's stretch (ζ, γ) and the regulariser's β schedule, as in the paper.
ZETA, GAMMA = 1.1, -0.1
BETA_START, BETA_END = 20.0, 2.0


def _soft(v: torch.Tensor) -> torch.Tensor:
    return torch.clamp(torch.sigmoid(v) * (ZETA - GAMMA) + GAMMA, 0.0, 1.0)


def _crops(images: torch.Tensor, crop: tuple[int, int] | None, seed: int) -> torch.Tensor:
    if crop is None:
        return images
    h, w = images.shape[-2:]
    ch, cw = min(crop[0], h), min(crop[1], w)
    rng = np.random.default_rng(seed)
    out = []
    for image in images:
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        out.append(image[..., top : top + ch, left : left + cw])
    return torch.stack(out)


def adaround(
    config: AdaRoundConfig,
    quantizer: QdqQuantizer,
    inputs: np.ndarray,
    export_size: tuple[int, int],
    log: Callable[[str], None],
) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """Round every quantized conv of the int8 graph ``quantizer`` last wrote, layer by layer;
    returns the float graph it quantized with the rounded weights, and the per-layer record
    (output error with nearest and adaptive rounding on held-out frames, weights moved)."""
    float_graph, student, teacher = replay(quantizer, export_size)
    log(f"quantize: AdaRound of {len(student.convs)} int8 conv(s) on {len(inputs)} frame(s)")
    torch.manual_seed(config.seed)
    batch = _crops(torch.from_numpy(inputs), config.crop, config.seed)
    held = max(1, len(batch) // 4)
    fit, held_out = batch[:-held], batch[-held:]
    teacher_nodes = {n.name: n for n in teacher.nodes}
    x_names = {name: student.conv_nodes[name].inputs[0] for name in student.convs}
    y_names = {name: teacher_nodes[name].outputs[0] for name in student.convs}
    with torch.no_grad():
        x_fit, x_held = (student.tensors(b, x_names.values()) for b in (fit, held_out))
        y_fit, y_held = (teacher.tensors(b, y_names.values()) for b in (fit, held_out))
    qmax = 64 if student.grid.reduce_range else 127
    rng = np.random.default_rng(config.seed)
    rows: list[dict[str, Any]] = []
    with progress_bar() as bar:
        task = bar.add_task("AdaRound", total=len(student.convs), info="")
        for node_name, weight_name in student.convs.items():
            x, y = x_names[node_name], y_names[node_name]
            layer = _Layer(student, node_name)
            fit_set = layer.samples(x_fit[x], y_fit[y], config.positions, rng)
            held_set = layer.samples(x_held[x], y_held[y], config.positions, rng)
            parameter = student.weight(weight_name)
            nearest = student.fake_weight(weight_name).detach()
            rounded, moved = _round_layer(config, layer, parameter.detach(), fit_set, qmax, rng)
            rows.append(
                {
                    "node": node_name,
                    "held_out_mse_nearest": layer.error(nearest, held_set),
                    "held_out_mse_adaround": layer.error(rounded, held_set),
                    "weights_moved": moved,
                }
            )
            with torch.no_grad():
                parameter.copy_(rounded)
            bar.advance(task)
    trained = student.trained()
    rounded_names = set(student.convs.values())
    out = onnx.ModelProto()
    out.CopyFrom(float_graph)
    for init in out.graph.initializer:
        if init.name in rounded_names:
            init.CopyFrom(numpy_helper.from_array(trained[init.name].astype(np.float32), init.name))
    better = sum(r["held_out_mse_adaround"] < r["held_out_mse_nearest"] for r in rows)
    log(f"quantize: AdaRound lowered the held-out output error of {better} of {len(rows)} conv(s)")
    return out, {
        "convs": len(rows),
        "convs_improved": better,
        "frames_fitted": len(fit),
        "frames_held_out": len(held_out),
        "iterations": config.iterations,
        "layers": rows,
    }


class _Layer:
    """A conv as a matrix product over sampled output positions: the same arithmetic as the
    convolution there, and cheap to differentiate (a depthwise conv's weight gradient over
    whole maps costs PyTorch's CPU kernels ~0.2 s per step)."""

    def __init__(self, student: QdqNetwork, node_name: str) -> None:
        node = student.conv_nodes[node_name]
        self.attrs = node.attrs
        self.groups = int(node.attrs.get("group", 1))
        self.student = student
        bias = student.conv_bias(node_name)
        self.bias = None if bias is None else bias.detach()

    def samples(
        self, x: torch.Tensor, y: torch.Tensor, count: int, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(patches P × C·kh·kw, targets P × O) at ``count`` random output positions."""
        top, left, bottom, right = self.attrs.get("pads", [0, 0, 0, 0])
        kh, kw = self.attrs.get("kernel_shape", [1, 1])
        x = F.pad(x, (left, right, top, bottom))
        per = max(1, count // len(x))
        patches, targets = [], []
        for i in range(len(x)):
            cols = F.unfold(
                x[i : i + 1],
                (kh, kw),
                dilation=tuple(self.attrs.get("dilations", [1, 1])),
                stride=tuple(self.attrs.get("strides", [1, 1])),
            )[0]
            flat = y[i].reshape(y.shape[1], -1)
            pick = torch.from_numpy(rng.choice(flat.shape[1], min(per, flat.shape[1]), False))
            patches.append(cols[:, pick].T)
            targets.append(flat[:, pick].T)
        return torch.cat(patches), torch.cat(targets)

    def output(self, weight: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        g = self.groups
        w = weight.reshape(g, weight.shape[0] // g, -1)
        out = torch.einsum("pgk,gok->pgo", patches.reshape(len(patches), g, -1), w)
        out = out.reshape(len(patches), -1)
        return out if self.bias is None else out + self.bias

    def error(self, weight: torch.Tensor, data: tuple[torch.Tensor, torch.Tensor]) -> float:
        with torch.no_grad():
            return float(F.mse_loss(self.output(weight, data[0]), data[1]))


def _round_layer(
    config: AdaRoundConfig,
    layer: _Layer,
    weight: torch.Tensor,
    data: tuple[torch.Tensor, torch.Tensor],
    qmax: int,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, int]:
    """The layer's weights on the grid with learned up/down rounding; how many moved from
    nearest. The element that sets a channel's scale keeps its nearest rounding."""
    dims = list(range(1, weight.ndim))
    if layer.student.grid.per_channel:
        scale = (weight.abs().amax(dim=dims, keepdim=True) / qmax).clamp(min=1e-12)
    else:
        scale = (weight.abs().max() / qmax).clamp(min=1e-12).reshape([1] * weight.ndim)
    steps = weight / scale
    floor = torch.floor(steps)
    rest = steps - floor
    nearest = torch.round(steps)
    fixed = steps.abs() >= qmax - 0.5  # the extremes set the scale: they stay as they are
    # h(V) starts at the fractional part, so the soft weight starts at the float weight
    v = torch.log((rest - GAMMA) / (ZETA - rest)).clamp(-8, 8).requires_grad_(True)
    optimizer = torch.optim.Adam([v], lr=config.lr)
    patches, targets = data
    batch = min(len(patches), 1024)
    for it in range(config.iterations):
        beta = BETA_START + (BETA_END - BETA_START) * it / max(1, config.iterations - 1)
        h = _soft(v)
        q = torch.where(fixed, nearest, torch.clamp(floor + h, -qmax, qmax))
        idx = torch.from_numpy(rng.choice(len(patches), size=batch, replace=False))
        reconstruction = F.mse_loss(layer.output(q * scale, patches[idx]), targets[idx])
        regulariser = (1 - (2 * h - 1).abs().pow(beta))[~fixed].sum()
        # the output error alone decides the first fifth; then the regulariser pushes to 0/1
        warm = it >= config.iterations // 5
        loss = reconstruction + config.regularisation * regulariser * warm
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        up = (_soft(v) >= 0.5).float()
        hard = torch.where(fixed, nearest, torch.clamp(floor + up, -qmax, qmax))
    return (hard * scale).detach(), int((hard != nearest).sum())
