"""A short fine-tune of a converted network on the train split (after an output-stride change).

Targets are the ground-truth labels, or, with ``distill``, the original network's own
predictions, which needs no annotation at all.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from .errors import CmsnetError
from .progress import progress_bar
from .steps.base import StepContext
from .train import AugmentConfig, augment_batch


def finetune(
    ctx: StepContext,
    epochs: int,
    lr: float,
    batch_size: int,
    targets: Literal["labels", "distill"] = "labels",
) -> dict[str, Any]:
    frames, images, labels = ctx.load(ctx.data.split("train"))
    if len(images) < 2:
        raise CmsnetError("fine-tuning needs at least 2 usable train frames")
    if targets == "distill":
        with torch.inference_mode():
            ctx.reference.output = "argmax"
            from .data.kamino import normalise_batch

            labels = np.concatenate(
                [
                    ctx.reference(torch.from_numpy(normalise_batch(images[i : i + 1]))).numpy()
                    for i in range(len(images))
                ]
            ).astype(np.uint8)
            ctx.reference.output = "softmax"
    model = ctx.model
    output = model.output
    model.output = "logits"
    optimizer = torch.optim.SGD(model.parameters(), lr=lr, momentum=0.9)
    steps = epochs * math.ceil(len(images) / batch_size)
    augment = AugmentConfig()
    losses = []
    with progress_bar() as bar:
        task = bar.add_task("fine-tuning", total=steps, info="")
        for step in range(steps):
            rng = np.random.default_rng([ctx.seed, step])
            idx = rng.choice(len(images), size=max(2, min(batch_size, len(images))), replace=False)
            x, y = augment_batch(images[idx], labels[idx], augment, rng)
            for group in optimizer.param_groups:
                group["lr"] = lr * (1 - step / steps) ** 0.9
            model.train()
            loss = F.cross_entropy(model(x), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
            bar.update(task, advance=1, info=f"loss {loss.item():.3f}")
    model.eval()
    model.output = output
    return {"frames": len(frames), "steps": steps, "targets": targets, "final_loss": losses[-1]}
