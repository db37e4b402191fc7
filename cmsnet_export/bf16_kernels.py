"""Which convs of a network this CPU's bf16 kernels get wrong, and computing those in fp32
while the rest trains in bf16.

Measured (torch 2.13.0+cpu, AMD EPYC family 26 model 2, Zen 5 with AVX-512 BF16, 2026-12-25):
in channels-last bf16, the weight gradient of a dilated depthwise 3×3 conv (240 channels, a batch
of 4 31×49 maps) is garbage on every one of 100 random batches, off by 1e31–1e35 against fp64
(cosine with the true gradient about 0), while its output and input gradient, and the same conv
undilated, are right to 0.3 %; no undilated conv of CM0–CM8 is off by more than 5 % (a 241×385
crop). CM0's dilated blocks at output stride 8
are such convs, and its bf16 fine-tune ended in NaN; at output stride 16 CM3's (16×25 maps) are
right. The fault depends on oneDNN's kernel choice (ISA, shape, version), so each conv is checked
on this machine at the shape it trains at (the first batch's: with `crop: null` and scale jitter
later batches differ), rather than listed by rule.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

#: a bf16 output or gradient further than this from fp32's (relative L2) is wrong, not rounded:
#: right ones measured 0.2–0.3 %, wrong ones 1e31 and more
TOLERANCE = 0.05


def wrong_bf16_convs(model: nn.Module, x: torch.Tensor) -> list[str]:
    """The names of ``model``'s convs whose channels-last bf16 output, input gradient or weight
    gradient differs from fp32's, on random inputs of the shape each conv sees when ``x`` goes
    through ``model``. Convs that share their settings and input shape are checked once."""
    shapes: dict[str, torch.Size] = {}
    convs = {n: m for n, m in model.named_modules() if isinstance(m, nn.Conv2d)}

    def seen(name: str) -> Any:
        def hook(_module: nn.Module, args: tuple[torch.Tensor, ...]) -> None:
            shapes.setdefault(name, args[0].shape)

        return hook

    handles = [m.register_forward_pre_hook(seen(n)) for n, m in convs.items()]
    training = model.training
    try:
        with torch.no_grad():
            model.eval()(x)  # eval: the pass must not move BN's running statistics
    finally:
        model.train(training)
        for handle in handles:
            handle.remove()
    verdicts: dict[tuple[Any, ...], bool] = {}
    wrong = []
    for name, shape in shapes.items():
        conv = convs[name]
        settings = (conv.stride, conv.padding, conv.dilation, conv.groups)
        key = (tuple(shape), tuple(conv.weight.shape), *settings)
        if key not in verdicts:
            verdicts[key] = _bf16_is_wrong(conv, shape)
        if verdicts[key]:
            wrong.append(name)
    return wrong


def _bf16_is_wrong(conv: nn.Conv2d, shape: torch.Size) -> bool:
    """One forward and backward pass of ``conv``'s settings in channels-last bf16 against the
    same bf16-representable values in fp32."""
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(shape, generator=generator).bfloat16().float()
    w = conv.weight.detach().bfloat16().float()

    def apply(inputs: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        return conv._conv_forward(inputs, weight, None)  # the module's own padding mode

    g = torch.randn(apply(x, w).shape, generator=generator).bfloat16()

    def passes(dtype: torch.dtype, layout: torch.memory_format) -> list[torch.Tensor]:
        xx = x.to(dtype).contiguous(memory_format=layout).detach().clone().requires_grad_(True)
        ww = w.to(dtype).detach().clone().requires_grad_(True)
        y = apply(xx, ww)
        y.backward(g.to(dtype).contiguous(memory_format=layout))
        assert xx.grad is not None and ww.grad is not None
        return [y.float(), xx.grad.float(), ww.grad.float()]

    truths = passes(torch.float32, torch.contiguous_format)
    for bf16, truth in zip(passes(torch.bfloat16, torch.channels_last), truths, strict=True):
        error = (bf16 - truth).norm() / truth.norm().clamp(min=1e-30)
        if not bool(error <= TOLERANCE):  # NaN counts as wrong
            return True
    return False


@contextmanager
def in_fp32(model: nn.Module, names: list[str]) -> Iterator[None]:
    """The named submodules of ``model`` compute in fp32 inside a bf16 autocast region (their
    input cast up, their output left fp32 for the next op to cast down)."""
    modules = dict(model.named_modules())
    originals = {}
    for name in names:
        module = modules[name]
        originals[name] = module.forward

        def fp32_forward(x: torch.Tensor, _forward: Any = module.forward) -> torch.Tensor:
            with torch.autocast("cpu", enabled=False):
                return _forward(x.float())  # type: ignore[no-any-return]

        module.forward = fp32_forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        for name, forward in originals.items():
            modules[name].forward = forward  # type: ignore[method-assign]
