"""The QDQ graph as a torch module: the int8 network that ships, differentiable.

AdaRound and quantization-aware fine-tuning need gradients through the int8 network with its
quantization points exactly where the target preset put them (which tensors, which share a
scale, which nodes stay float). Rather than re-deriving those points on the PyTorch model, the
QDQ graph onnxruntime's quantizer wrote is replayed op by op in torch, so there is one definition
of the int8 network: the preset's.

- An activation ``QuantizeLinear → DequantizeLinear`` pair becomes a fake quantization with a
  learnable scale and zero point (LSQ, Esser et al. 2020, as PyTorch's own
  ``_fake_quantize_learnable_per_tensor_affine`` implements it), one per scale initializer, so
  tensors the quantizer made share a scale (a Resize and its input) share it here too.
- A quantized weight becomes its float value (a parameter, from the float graph) fake-quantized
  on the preset's :class:`~.weights.WeightGrid`, its scale recomputed from the weight as
  onnxruntime will when it re-quantizes the trained weights; a quantized bias is its float value
  on its int32 grid. Both are rounded as onnxruntime's quantizer rounds them (a division, half
  to even): a bias rounding moves an output by a fraction of a step, but at a boundary that flips
  the value, and flips grow through the network (measured 2026-12-24, CM3 at 121×193, 7-bit
  per-channel weights, bias correction, 6 frames: with the float bias and torch's
  multiply-by-inverse weight rounding the replay's KL to the float graph was 22 % below the
  file's evaluated op by op, rounded as here 2.5 % above it; what is left is float32 summation
  order. ONNX Runtime's fused int8 kernels, on the same file, gave 11 % below op by op).
- Float islands stay float; every other op runs as the ONNX operator defines it.

The module runs at any input size (training uses crops): a ``Resize`` whose target size was a
constant of the export takes the size of the first tensor that had that size at export time
(the graph input for the final upsample, the stride-16 features for GPP's broadcast), which is
the size it has in the PyTorch model at that input size too.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import helper, numpy_helper
from torch import nn

from ..errors import RecipeError
from .weights import WeightGrid

if TYPE_CHECKING:
    from .quantizer import QdqQuantizer

#: What ONNX's QuantizeLinear saturates to, per output type.
_QUANT_RANGE = {np.dtype(np.uint8): (0, 255), np.dtype(np.int8): (-128, 127)}


def _round(x: torch.Tensor) -> torch.Tensor:
    """Round half to even, as onnxruntime's quantizer does, with a straight-through gradient."""
    return x + (torch.round(x) - x).detach()


@dataclass(frozen=True)
class _Node:
    op: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    attrs: dict[str, Any]
    name: str


def _attrs(node: onnx.NodeProto) -> dict[str, Any]:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


class ActivationQuantizer(nn.Module):
    """One activation scale and zero point, learnable (LSQ), with ONNX's Q saturation."""

    def __init__(self, scale: float, zero_point: int, dtype: np.dtype, symmetric: bool) -> None:
        super().__init__()
        self.qmin, self.qmax = _QUANT_RANGE[np.dtype(dtype)]
        self.symmetric = symmetric
        self.initial_scale = float(scale)
        self.scale = nn.Parameter(torch.tensor([float(scale)], dtype=torch.float32))
        self.zero_point = nn.Parameter(
            torch.tensor([float(zero_point)], dtype=torch.float32), requires_grad=not symmetric
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # LSQ's gradient scale 1/sqrt(N · Qp) keeps the step size's updates in line with the
        # weights' whatever the tensor's size
        per_sample = x.numel() / max(1, x.shape[0])
        grad = 1.0 / float(np.sqrt(per_sample * self.qmax))
        return torch._fake_quantize_learnable_per_tensor_affine(
            x,
            self.scale.clamp(min=1e-8),
            self.zero_point.clamp(self.qmin, self.qmax),
            self.qmin,
            self.qmax,
            grad,
        )

    def range(self) -> tuple[float, float]:
        """(rmin, rmax) from which onnxruntime's quantizer computes this scale and zero point:
        its symmetric int8 range is [−127, 127], its asymmetric ones the type's full range."""
        scale = max(float(self.scale.detach()), 1e-8)
        if self.symmetric:
            return -127 * scale, 127 * scale
        zero = float(min(max(round(float(self.zero_point.detach())), self.qmin), self.qmax))
        return (self.qmin - zero) * scale, (self.qmax - zero) * scale


class QdqNetwork(nn.Module):
    """A QDQ ONNX graph replayed in torch; see the module docstring.

    ``qdq`` is the quantizer's output, ``float_weights`` the initializers of the float graph it
    quantized (the trainable starting point), ``grid`` the preset's weight grid and
    ``export_size`` the input H×W the graph was exported at.
    """

    def __init__(
        self,
        qdq: onnx.ModelProto,
        float_weights: dict[str, np.ndarray],
        grid: WeightGrid,
        export_size: tuple[int, int],
    ) -> None:
        super().__init__()
        if not grid.symmetric:
            raise RecipeError("quantize: AdaRound/QAT need symmetric weights (weight_symmetric)")
        self.grid = grid
        graph = qdq.graph
        self._consts: dict[str, np.ndarray] = {
            i.name: numpy_helper.to_array(i) for i in graph.initializer
        }
        for node in graph.node:
            if node.op_type == "Constant":
                self._consts[node.output[0]] = numpy_helper.to_array(_attrs(node)["value"])
        inits = set(self._consts)
        self.input_name = next(i.name for i in graph.input if i.name not in inits)
        self.nodes = [
            _Node(n.op_type, tuple(n.input), tuple(n.output), _attrs(n), n.name)
            for n in graph.node
            if n.op_type != "Constant"
        ]
        producers = {o: n for n in self.nodes for o in n.outputs}
        self.weights = nn.ParameterDict()
        self.biases = nn.ParameterDict()
        self.quantizers = nn.ModuleDict()
        self._weight_of: dict[str, str] = {}  # DQ output → float weight name
        self._bias_of: dict[str, str] = {}  # DQ output → float bias name
        self._weight_axis: dict[str, int] = {}
        self._activations(inits, producers)
        for node in self.nodes:
            if node.op == "DequantizeLinear" and node.inputs[0] in inits:
                self._constant(node.inputs[0], node, float_weights)
            elif node.op == "DequantizeLinear" and node.inputs[0] in producers:
                q = producers[node.inputs[0]]
                if q.op == "QuantizeLinear" and q.inputs[0] in inits:  # float weight, Q/DQ
                    self._constant(q.inputs[0], node, float_weights)
        #: quantized-weight convs in graph order, with their float weight's name
        self.convs: dict[str, str] = {
            n.name: self._weight_of[n.inputs[1]]
            for n in self.nodes
            if n.op == "Conv" and n.inputs[1] in self._weight_of
        }
        self.conv_nodes = {n.name: n for n in self.nodes if n.name in self.convs}
        #: a conv with an int32 bias → the quantizer of its input, whose scale sets the bias's
        self._bias_input: dict[str, str] = {
            n.name: self._quantizer_of[producers[n.inputs[0]].inputs[0]]
            for n in self.conv_nodes.values()
            if len(n.inputs) > 2 and n.inputs[2] in self._bias_of
        }
        for name, value in float_weights.items():
            if name in self._consts and name not in self._weight_axis:
                self._consts[name] = value  # float islands read the float graph's weights
        self._resize_reference: dict[str, str | None] = {}
        self._record_sizes(export_size)

    # ---------------------------------------------------------------- construction

    @staticmethod
    def _key(name: str) -> str:
        return name.replace(".", "·")  # ParameterDict/ModuleDict keys may not contain dots

    def _activations(self, inits: set[str], producers: dict[str, _Node]) -> None:
        """One learnable quantizer per group of activation scales onnxruntime ties together.

        The quantizer gives an op such as Relu or Resize its output's scale on its input too
        (two scale initializers, one value): trained apart, the two would drift and the
        re-quantized graph would get one of them. Scales equal at calibration and joined by a
        single op are therefore one quantizer here, as they are one range there.
        """
        quants = [n for n in self.nodes if n.op == "QuantizeLinear" and n.inputs[0] not in inits]
        params = {
            q.inputs[1]: (
                float(self._consts[q.inputs[1]]),
                self._consts[q.inputs[2]] if len(q.inputs) > 2 else np.uint8(0),
            )
            for q in quants
        }
        parent = {name: name for name in params}

        def root(name: str) -> str:
            while parent[name] != name:
                name = parent[name]
            return name

        scale_of_q = {q.outputs[0]: q.inputs[1] for q in quants}
        read_scale = {  # a DQ output → the activation scale it dequantizes with
            n.outputs[0]: scale_of_q[n.inputs[0]]
            for n in self.nodes
            if n.op == "DequantizeLinear" and n.inputs[0] in scale_of_q
        }
        quantized_by: dict[str, list[str]] = {}
        for q in quants:
            quantized_by.setdefault(q.inputs[0], []).append(q.inputs[1])
        for node in self.nodes:
            if node.op in ("QuantizeLinear", "DequantizeLinear"):
                continue
            for a in (read_scale[i] for i in node.inputs if i in read_scale):
                for b in quantized_by.get(node.outputs[0], []):
                    same = params[a][0] == params[b][0] and params[a][1] == params[b][1]
                    if same and root(a) != root(b):
                        parent[root(a)] = root(b)
        for name, (scale, zero) in params.items():
            key = self._key(root(name))
            if key not in self.quantizers:
                symmetric = zero.dtype == np.int8 and int(zero) == 0
                self.quantizers[key] = ActivationQuantizer(scale, int(zero), zero.dtype, symmetric)
        self._quantizer_of = {q.outputs[0]: self._key(root(q.inputs[1])) for q in quants}
        self._scale_group = {name: self._key(root(name)) for name in params}

    def _constant(self, stored: str, dq: _Node, float_weights: dict[str, np.ndarray]) -> None:
        """A weight (int8 behind a DQ, or float behind Q/DQ) or a bias, as a float parameter."""
        name = stored[: -len("_quantized")] if stored.endswith("_quantized") else stored
        if name not in float_weights:
            raise RecipeError(f"quantize: the QDQ graph's {stored!r} has no float original")
        value = torch.from_numpy(np.array(float_weights[name], dtype=np.float32))
        if value.ndim == 1:
            self.biases[self._key(name)] = nn.Parameter(value)
            self._bias_of[dq.outputs[0]] = name
        else:
            self.weights[self._key(name)] = nn.Parameter(value)
            self._weight_of[dq.outputs[0]] = name
            self._weight_axis[name] = int(dq.attrs.get("axis", 0))

    def _record_sizes(self, export_size: tuple[int, int]) -> None:
        """One pass at the export size: for each Resize, the first tensor that had its output's
        size then, whose size it takes at any other input size."""
        h, w = export_size
        targets: dict[str, tuple[int, int]] = {}
        first = next(n for n in self.nodes if self.input_name in n.inputs)
        nhwc = first.op in ("Cast", "Transpose")
        x = torch.zeros(1, h, w, 3) if nhwc else torch.zeros(1, 3, h, w)
        with torch.no_grad():
            values = self._run(x, export_targets=targets)
        earliest: dict[tuple[int, int], str] = {(h, w): self.input_name}
        for name, value in values.items():
            if isinstance(value, torch.Tensor) and value.ndim == 4:
                earliest.setdefault((int(value.shape[-2]), int(value.shape[-1])), name)
        outputs = {n.name: n.outputs[0] for n in self.nodes}
        for node_name, target in targets.items():
            reference = earliest.get(target)
            self._resize_reference[node_name] = (
                None if reference == outputs[node_name] else reference
            )

    # ---------------------------------------------------------------- parameters

    def fake_weight(self, name: str) -> torch.Tensor:
        """The weight as the int8 graph holds it: on the grid, scale from the current values,
        rounded as onnxruntime's quantizer rounds it (``w / scale``, half to even)."""
        qmax = 64 if self.grid.reduce_range else 127
        scale = self.weight_scale(name)
        return torch.clamp(_round(self.weights[self._key(name)] / scale), -qmax, qmax) * scale

    def weight_scale(self, name: str) -> torch.Tensor:
        """The weight's scale (per tensor, or per channel shaped to broadcast), from its current
        values and without a gradient, as onnxruntime computes it: max |w| / qmax."""
        w = self.weights[self._key(name)].detach()
        qmax = 64 if self.grid.reduce_range else 127
        if not self.grid.per_channel:
            return (w.abs().max() / qmax).clamp(min=1e-12)
        axis = self._weight_axis[name]
        dims = [d for d in range(w.ndim) if d != axis]
        shape = [1] * w.ndim
        shape[axis] = w.shape[axis]
        return (w.abs().amax(dim=dims) / qmax).clamp(min=1e-12).reshape(shape)

    def weight(self, name: str) -> nn.Parameter:
        return self.weights[self._key(name)]

    def conv_bias(self, node_name: str) -> torch.Tensor | None:
        """The bias conv ``node_name`` adds as the int8 graph computes it (None without one): on
        the int32 grid where the graph stores it so (the onnxruntime preset), float where the
        target folds float biases (tensorrt). AdaRound fits each layer's rounding against the
        output the file will compute, so it must add the bias the file holds."""
        node = self.conv_nodes[node_name]
        if len(node.inputs) < 3 or not node.inputs[2]:
            return None
        name = node.inputs[2]
        if name not in self._bias_of:
            return torch.as_tensor(self._value(name, {}))
        bias = self.biases[self._key(self._bias_of[name])]
        return self._int32_bias(node_name, bias) if node_name in self._bias_input else bias

    def trained(self) -> dict[str, np.ndarray]:
        """The float weights and biases as trained: what goes back into the float graph."""
        out = {n: self.weight(n).detach().numpy().copy() for n in self._weight_axis}
        for name in self._bias_of.values():
            out[name] = self.biases[self._key(name)].detach().numpy().copy()
        return out

    def ranges(self) -> dict[str, tuple[float, float]]:
        """Each quantized tensor's (rmin, rmax), keyed as onnxruntime's ranges file is."""
        out = {}
        for scale_name, key in self._scale_group.items():
            tensor = scale_name[: -len("_scale")] if scale_name.endswith("_scale") else scale_name
            quantizer = self.quantizers[key]
            assert isinstance(quantizer, ActivationQuantizer)
            out[tensor] = quantizer.range()
        return out

    def learned_scales(self) -> dict[str, ActivationQuantizer]:
        """Every activation scale initializer of the QDQ graph → the quantizer that learns it."""
        out = {}
        for scale_name, key in self._scale_group.items():
            quantizer = self.quantizers[key]
            assert isinstance(quantizer, ActivationQuantizer)
            out[scale_name] = quantizer
        return out

    # ---------------------------------------------------------------- running

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The graph's last float tensor before an ArgMax (labels are not differentiable)."""
        return self._run(x)["__output__"]

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The logits before the final upsample to the input size (what distillation compares)."""
        return self._run(x, stop_at_final_resize=True)["__output__"]

    def tensors(self, x: torch.Tensor, names: Iterable[str]) -> dict[str, torch.Tensor]:
        """The named tensors (a conv's input, say) of one pass."""
        values = self._run(x)
        return {n: values[n] for n in names}

    def _run(
        self,
        x: torch.Tensor,
        stop_at_final_resize: bool = False,
        export_targets: dict[str, tuple[int, int]] | None = None,
    ) -> dict[str, Any]:
        values: dict[str, Any] = {self.input_name: x}
        last: torch.Tensor | None = None
        for node in self.nodes:
            if node.op == "ArgMax":
                break
            if node.op == "Resize":
                final = self._resize_reference.get(node.name) == self.input_name
                if stop_at_final_resize and final:
                    break
                result = [self._resize(node, values, export_targets)]
            else:
                result = self._op(node, values)
            for name, value in zip(node.outputs, result, strict=False):
                values[name] = value
            if isinstance(result[0], torch.Tensor) and result[0].is_floating_point():
                last = result[0]
        values["__output__"] = last
        return values

    def _value(self, name: str, values: dict[str, Any]) -> Any:
        if name in values:
            return values[name]
        if name in self._consts:
            value = self._consts[name]
            return torch.from_numpy(np.array(value)) if value.dtype.kind == "f" else value
        if name == "":
            return None
        raise RecipeError(f"quantize: tensor {name!r} of the QDQ graph is never computed")

    def _op(self, node: _Node, values: dict[str, Any]) -> list[Any]:
        op, a = node.op, node.attrs
        args = [self._value(i, values) for i in node.inputs]
        if op == "QuantizeLinear":
            key = self._quantizer_of.get(node.outputs[0])
            return [self.quantizers[key](args[0]) if key else args[0]]
        if op == "DequantizeLinear":
            out = node.outputs[0]
            if out in self._weight_of:
                return [self.fake_weight(self._weight_of[out])]
            if out in self._bias_of:
                return [self.biases[self._key(self._bias_of[out])]]
            return [args[0]]  # an activation's DQ: its Q already fake-quantized it
        if op == "Identity":
            return [args[0]]
        if op == "Conv":
            if node.name in self._bias_input:
                args[2] = self._int32_bias(node.name, args[2])
            return [self._conv(args, a)]
        if op == "Relu":
            return [F.relu(args[0])]
        if op == "Clip":
            low = float(args[1]) if len(args) > 1 and args[1] is not None else a.get("min")
            high = float(args[2]) if len(args) > 2 and args[2] is not None else a.get("max")
            return [torch.clamp(args[0], low, high)]
        if op in ("Add", "Sub", "Mul", "Div"):
            left, right = (v if isinstance(v, torch.Tensor) else torch.as_tensor(v) for v in args)
            binary: dict[str, Any] = {
                "Add": torch.add,
                "Sub": torch.sub,
                "Mul": torch.mul,
                "Div": torch.div,
            }
            return [binary[op](left, right)]
        if op == "Concat":
            if all(isinstance(v, np.ndarray) for v in args):  # shape arithmetic
                return [np.concatenate([np.asarray(v).reshape(-1) for v in args])]
            return [torch.cat(args, dim=int(a["axis"]))]
        if op == "GlobalAveragePool":
            return [args[0].mean(dim=(2, 3), keepdim=True)]
        if op == "ReduceMean":
            axes = a.get("axes")
            if axes is None and len(args) > 1 and args[1] is not None:
                axes = [int(v) for v in np.asarray(args[1]).reshape(-1)]
            if axes is None:
                raise RecipeError(f"quantize: ReduceMean {node.name} over all axes is not replayed")
            return [args[0].mean(dim=tuple(axes), keepdim=bool(a.get("keepdims", 1)))]
        if op == "Shape":
            return [np.array(args[0].shape, dtype=np.int64)]
        if op == "Slice":
            return [self._slice(args)]
        if op == "Cast":
            return [args[0].float() if isinstance(args[0], torch.Tensor) else args[0]]
        if op == "Transpose":
            return [args[0].permute(*a["perm"])]
        if op == "Softmax":
            return [torch.softmax(args[0], dim=int(a.get("axis", -1)))]
        raise RecipeError(
            f"quantize: the QDQ graph has a {op} node ({node.name}) that the torch replay "
            "(AdaRound, QAT) does not know"
        )

    def _int32_bias(self, node_name: str, bias: torch.Tensor) -> torch.Tensor:
        """The bias as the int8 graph holds it: on the int32 grid of step input scale × weight
        scale, as onnxruntime's quantizer rounds it (a float64 division, half to even). Its
        rounding moves an output by a small fraction of a step, enough to flip values that
        lie near a boundary: the float bias would replay another network."""
        quantizer = self.quantizers[self._bias_input[node_name]]
        assert isinstance(quantizer, ActivationQuantizer)
        weight_scale = self.weight_scale(self.convs[node_name]).reshape(-1)
        step = (quantizer.scale.detach().clamp(min=1e-8) * weight_scale).double()
        rounded = (torch.round(bias.detach().double() / step) * step).float()
        return bias + (rounded - bias).detach()

    @staticmethod
    def _slice(args: list[Any]) -> np.ndarray:
        data = np.asarray(args[0])
        starts, ends = (np.asarray(v).reshape(-1) for v in args[1:3])
        axes = np.asarray(args[3]).reshape(-1) if len(args) > 3 and args[3] is not None else None
        index = [slice(None)] * data.ndim
        for i, (start, end) in enumerate(zip(starts, ends, strict=True)):
            index[int(axes[i]) if axes is not None else i] = slice(int(start), int(end))
        return data[tuple(index)]

    @staticmethod
    def _conv(args: list[Any], a: dict[str, Any]) -> torch.Tensor:
        x, w = args[0], args[1]
        b = args[2] if len(args) > 2 else None
        top, left, bottom, right = a.get("pads", [0, 0, 0, 0])
        padding: tuple[int, int] = (top, left)
        if (top, left) != (bottom, right):  # TensorFlow's asymmetric padding
            x, padding = F.pad(x, (left, right, top, bottom)), (0, 0)
        return F.conv2d(
            x,
            w,
            b,
            stride=tuple(a.get("strides", [1, 1])),
            padding=padding,
            dilation=tuple(a.get("dilations", [1, 1])),
            groups=int(a.get("group", 1)),
        )

    def _resize(
        self,
        node: _Node,
        values: dict[str, Any],
        export_targets: dict[str, tuple[int, int]] | None,
    ) -> torch.Tensor:
        x = values[node.inputs[0]]
        reference = self._resize_reference.get(node.name) if export_targets is None else None
        if reference is not None:
            size = (int(values[reference].shape[-2]), int(values[reference].shape[-1]))
        elif len(node.inputs) > 3 and node.inputs[3]:
            sizes = np.asarray(self._value(node.inputs[3], values)).reshape(-1)
            size = (int(sizes[-2]), int(sizes[-1]))
        else:
            scales = np.asarray(self._value(node.inputs[2], values)).reshape(-1)
            size = (round(x.shape[-2] * float(scales[-2])), round(x.shape[-1] * float(scales[-1])))
        if export_targets is not None:
            export_targets[node.name] = size
        mode = _text(node.attrs.get("mode", "nearest"))
        transform = _text(node.attrs.get("coordinate_transformation_mode", "half_pixel"))
        if tuple(x.shape[-2:]) == (1, 1):
            return x.expand(*x.shape[:2], *size)  # a broadcast, whatever the mode
        if mode == "linear" and transform in ("half_pixel", "pytorch_half_pixel"):
            return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        if mode == "linear" and transform == "align_corners":
            return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        if mode == "nearest":
            return F.interpolate(x, size=size, mode="nearest")
        raise RecipeError(f"quantize: Resize {node.name} ({mode}, {transform}) is not replayed")


def replay(
    quantizer: QdqQuantizer, export_size: tuple[int, int]
) -> tuple[onnx.ModelProto, QdqNetwork, QdqNetwork]:
    """The float graph the quantizer's last int8 graph was made from, that int8 graph replayed
    (the student, from the float graph's weights: bias corrections included) and the quantizer's
    reference replayed (the teacher, frozen): the float network before any correction, which the
    int8 one is fitted to."""
    grid, reference = quantizer.preset.weight_grid, quantizer.reference
    float_graph = onnx.load(str(quantizer.float_input))
    weights = {i.name: numpy_helper.to_array(i) for i in float_graph.graph.initializer}
    student = QdqNetwork(onnx.load(str(quantizer.out)), weights, grid, export_size)
    own = {i.name: numpy_helper.to_array(i) for i in reference.graph.initializer}
    teacher = QdqNetwork(reference, own, grid, export_size).eval()
    for parameter in teacher.parameters():
        parameter.requires_grad_(False)
    return float_graph, student, teacher
