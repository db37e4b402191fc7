"""Training a CMSNet arrangement on the CPU, with the thesis's schedule, resumable and seeded.

Frames are decoded once at the model input size and kept in memory; each step draws a seeded
random crop/scale/flip/photometric augmentation, so a run is reproducible from (seed, step) alone
and a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from safetensors.torch import load_file, save_file

from .checkpoint import load_checkpoint, save_checkpoint
from .config_io import load_yaml_model
from .data.kamino import Frame, KaminoSet, load_frames, normalise_batch
from .data.labelme import CLASSES
from .data.sample import builtin_sample, resolve_data
from .errors import CheckpointError, CmsnetError
from .models.cmsnet import ArrangementConfig, CMSNet, arrangement
from .progress import console, progress_bar
from .runtimes import TorchPredictor
from .scoring import evaluate


class DataConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    root: Path | None = Field(None, description="Kamino root; none = built-in generated sample")
    sample_frames: int = Field(240, ge=1, description="frames of the built-in sample")
    sample_seed: int = 0


class AugmentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    flip: bool = True
    scale: tuple[float, float] = (0.75, 1.25)
    crop: tuple[int, int] | None = Field(
        (241, 385), description="training crop (h, w) taken from frames at the input size"
    )
    brightness: float = Field(0.2, ge=0)
    contrast: float = Field(0.2, ge=0)
    noise: float = Field(0.03, ge=0, description="std of Gaussian noise on the [-1, 1] input")
    cutmix: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="share of a batch's crops that get a box of another crop of the batch pasted "
        "in, its labels with it (CutMix, Yun et al. 2019); 0: off",
    )


class TrainConfig(BaseModel):
    """A training run (``cmsnet-export train TRAIN.yaml``)."""

    model_config = ConfigDict(extra="forbid")

    arrangement: str = "CM3"
    num_classes: int = Field(10, ge=2)
    input_size: tuple[int, int] = (483, 769)
    data: DataConfig = DataConfig()
    output: Path = Path("artifacts/checkpoints/model.safetensors")
    init: Path | None = Field(None, description="checkpoint whose weights start the run")
    init_from: Literal["all", "backbone"] = Field(
        "all",
        description="take every tensor of `init` (same arrangement shapes), or only its "
        "MobileNetV2 backbone, the head starting fresh (CM1/CM2/CM4–CM8 from CM3 or CM0)",
    )
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(4, ge=1)
    lr: float = Field(0.007, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    weight_decay: float = Field(4e-5, ge=0)
    poly_power: float = Field(0.9, gt=0)
    class_weights: Literal["none", "median_frequency"] | list[float] = "none"
    class_weight_power: float = Field(
        0.25, gt=0, le=1, description="exponent of median-frequency weights (1 = Eigen & Fergus)"
    )
    augment: AugmentConfig = AugmentConfig()
    val_every: int = Field(5, ge=1, description="epochs between validation runs")
    seed: int = 0
    threads: int = Field(2, ge=1)


def load_train_config(path: str | Path) -> TrainConfig:
    config = load_yaml_model(Path(path), TrainConfig)
    base = Path(path).resolve().parent
    updates: dict[str, Any] = {}
    for key in ("output", "init"):
        value = getattr(config, key)
        if value is not None and not value.is_absolute():
            updates[key] = (base / value).resolve()  # relative to the training YAML
    if config.data.root is not None and not config.data.root.is_absolute():
        updates["data"] = config.data.model_copy(
            update={"root": (base / config.data.root).resolve()}
        )
    return config.model_copy(update=updates)


def augment_batch(
    images: np.ndarray, labels: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(normalise_batch(images))
    y = torch.from_numpy(labels.astype(np.int64))
    if cfg.flip:
        flip = torch.from_numpy(rng.random(len(x)) < 0.5)
        x[flip] = x[flip].flip(-1)
        y[flip] = y[flip].flip(-1)
    scale = float(rng.uniform(*cfg.scale))
    if abs(scale - 1) > 1e-3:
        size = (max(8, round(x.shape[2] * scale)), max(8, round(x.shape[3] * scale)))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        y = F.interpolate(y[:, None].float(), size=size, mode="nearest")[:, 0].long()
    if cfg.crop is not None:
        ch, cw = min(cfg.crop[0], x.shape[2]), min(cfg.crop[1], x.shape[3])
        top = int(rng.integers(0, x.shape[2] - ch + 1))
        left = int(rng.integers(0, x.shape[3] - cw + 1))
        x = x[:, :, top : top + ch, left : left + cw]
        y = y[:, top : top + ch, left : left + cw]
    n = len(x)
    gain = torch.from_numpy(1 + rng.uniform(-cfg.contrast, cfg.contrast, n)).float()
    shift = torch.from_numpy(rng.uniform(-cfg.brightness, cfg.brightness, n)).float()
    x = x * gain[:, None, None, None] + shift[:, None, None, None]
    if cfg.noise:
        x = x + torch.from_numpy(rng.normal(0, cfg.noise, x.shape).astype(np.float32))
    if cfg.cutmix:
        x, y = cutmix(x, y, cfg.cutmix, rng)
    return x.clamp(-1, 1).contiguous(), y.contiguous()


def cutmix(
    x: torch.Tensor, y: torch.Tensor, share: float, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``share`` of the crops (each drawn alone), each with a box of another crop pasted in at
    the same place, labels alike: a scene no frame holds, whose labels stay exact (a pixel's
    label moves with it). The box covers 1 − λ of the crop, λ uniform, as Yun et al. draw it.

    For distillation the teacher labels the mixed crop, so the student is matched to the teacher
    on inputs beyond the frames (Beyer et al. 2022's "function matching").
    """
    n, _, h, w = x.shape
    if n < 2:
        return x, y
    order = rng.permutation(n)
    donor = dict(zip(order.tolist(), np.roll(order, 1).tolist(), strict=True))  # never itself
    mixed_x, mixed_y = x.clone(), y.clone()
    for i in range(n):
        if rng.random() >= share:
            continue
        side = np.sqrt(1.0 - rng.uniform())
        bh, bw = max(1, round(h * side)), max(1, round(w * side))
        top, left = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
        box = (slice(top, top + bh), slice(left, left + bw))
        mixed_x[i, :, box[0], box[1]] = x[donor[i], :, box[0], box[1]]
        mixed_y[i, box[0], box[1]] = y[donor[i], box[0], box[1]]
    return mixed_x, mixed_y


def _class_weights(config: TrainConfig, labels: np.ndarray) -> torch.Tensor | None:
    """Explicit weights, or median-frequency balancing raised to ``class_weight_power``.

    Plain median-frequency weights (power 1) give a 70 %-of-pixels background a weight near 0.01
    next to cones and persons, and a network trained from scratch then stops predicting
    background at all; a power of 0.25 keeps rare classes heard without that collapse.
    """
    if config.class_weights == "none":
        return None
    if isinstance(config.class_weights, list):
        if len(config.class_weights) != config.num_classes:
            raise CmsnetError(
                f"class_weights has {len(config.class_weights)} values, expected {config.num_classes}"
            )
        return torch.tensor(config.class_weights, dtype=torch.float32)
    freq = np.bincount(labels.reshape(-1), minlength=config.num_classes).astype(np.float64)
    freq = freq / freq.sum()
    present = freq > 0
    ratio = np.median(freq[present]) / np.where(present, freq, 1)
    weights = np.where(present, ratio**config.class_weight_power, 0.0)
    return torch.tensor(np.clip(weights, 0, 10), dtype=torch.float32)


def _resume_path(output: Path) -> Path:
    return output.with_name(output.stem + ".resume.safetensors")


def _save_resume(
    path: Path, model: CMSNet, optimizer: torch.optim.SGD, step: int, digest: str
) -> None:
    tensors = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items()}
    for i, param in enumerate(optimizer.param_groups[0]["params"]):
        buf = optimizer.state.get(param, {}).get("momentum_buffer")
        if buf is not None:
            tensors[f"momentum.{i}"] = buf.contiguous()
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata={"step": str(step), "config": digest})
    tmp.replace(path)


def _load_resume(path: Path, model: CMSNet, optimizer: torch.optim.SGD, digest: str) -> int:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as handle:
        meta = handle.metadata() or {}
    if meta.get("config") != digest:
        raise CmsnetError(
            "resume state was written by a different training config; delete it to start over",
            path,
        )
    tensors = load_file(str(path))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    for i, param in enumerate(optimizer.param_groups[0]["params"]):
        if f"momentum.{i}" in tensors:
            optimizer.state[param]["momentum_buffer"] = tensors[f"momentum.{i}"]
    return int(meta["step"])


#: Frames of one split as :func:`load_frames` returns them: (frames, images, labels).
Split = tuple[list[Frame], np.ndarray, np.ndarray]


def _initialise(model: CMSNet, init: Path, part: Literal["all", "backbone"]) -> None:
    """Start from another checkpoint's weights: all of them, or its backbone only (the heads of
    arrangements with other pyramids or a shortcut have other shapes). Every tensor taken must
    match in name and shape, so a wrong file is refused before training, not half-loaded."""
    source = load_checkpoint(init).model.state_dict()
    target = model.state_dict()
    keys = [k for k in target if part == "all" or k.startswith("backbone.")]
    wrong = [k for k in keys if k not in source or source[k].shape != target[k].shape]
    if wrong:
        hint = " (init_from: backbone takes the backbone only)" if part == "all" else ""
        raise CheckpointError(
            f"{len(wrong)} tensor(s) of {model.config.name} missing or of another shape in it, "
            f"e.g. {wrong[0]}{hint}",
            init,
        )
    model.load_state_dict({k: source[k] for k in keys}, strict=part == "all")


def train(config: TrainConfig, max_steps: int | None = None, log: Any = print) -> dict[str, Any]:
    """Train (or resume) and write the checkpoint; ``max_steps`` stops early (for tests/resume)."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    arch: ArrangementConfig = arrangement(
        config.arrangement, num_classes=config.num_classes, input_size=config.input_size
    )
    data, images, labels, val = _load_data(config, log)
    model = CMSNet(arch)
    if config.init is not None:
        _initialise(model, config.init, config.init_from)
    model.output = "logits"
    weights = _class_weights(config, labels)
    optimizer = torch.optim.SGD(
        model.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
    )
    steps_per_epoch = math.ceil(len(images) / config.batch_size)
    total = steps_per_epoch * config.epochs
    digest = config.model_copy(update={"threads": 1}).model_dump_json()
    resume = _resume_path(config.output)
    config.output.parent.mkdir(parents=True, exist_ok=True)
    step = _load_resume(resume, model, optimizer, digest) if resume.exists() else 0
    if step:
        log(f"resuming {resume} at step {step}/{total}")
    stop = total if max_steps is None else min(total, max_steps)
    history: list[dict[str, Any]] = []
    started = time.time()
    with progress_bar() as bar:
        task = bar.add_task("training", total=total, completed=step, info="")
        while step < stop:
            loss, lr = _sgd_step(model, optimizer, config, images, labels, weights, step, total)
            step += 1
            info = f"loss {loss:.3f}"
            if step % steps_per_epoch == 0 and (step // steps_per_epoch) % config.val_every == 0:
                miou = _validate(model, *val)
                history.append({"step": step, "loss": loss, "val_miou": miou})
                info += f" val mIoU {miou:.3f}"
                _save_resume(resume, model, optimizer, step, digest)
            bar.update(task, completed=step, info=info)
            if not console.is_terminal and (step % 100 == 0 or "val" in info):
                log(f"step {step}/{total} lr {lr:.5f} {info}")  # a log file gets plain lines
    if step < total:
        _save_resume(resume, model, optimizer, step, digest)
        log(f"stopped at step {step}/{total}; run again to resume")
        return {"step": step, "total_steps": total, "finished": False}
    metrics = _final_metrics(model, data, config.input_size, val)
    meta = {
        "seed": config.seed,
        "epochs": config.epochs,
        "steps": total,
        "train_seconds": round(time.time() - started, 1),
        "training": json.loads(config.model_dump_json()),
        "data": {"source": data.source, "frames": data.counts()},
        "history": history,
        "metrics": metrics,
    }
    save_checkpoint(model, config.output, CLASSES, meta)
    resume.unlink(missing_ok=True)
    return {"step": step, "total_steps": total, "finished": True, "metrics": metrics}


def _load_data(config: TrainConfig, log: Any) -> tuple[KaminoSet, np.ndarray, np.ndarray, Split]:
    """The data set, its train frames (images, labels) and its val split, at the input size."""
    data: KaminoSet = (
        resolve_data(config.data.root)
        if config.data.root is not None
        else builtin_sample(config.data.sample_frames, config.data.sample_seed)
    )
    log(f"data: {data.source}")
    _, images, labels = load_frames(data.split("train"), config.input_size)
    if len(images) < 2:
        raise CmsnetError(
            f"training needs at least 2 usable train frames, {data.source} has {len(images)}"
        )
    return data, images, labels, load_frames(data.split("val"), config.input_size)


def _sgd_step(
    model: CMSNet,
    optimizer: torch.optim.SGD,
    config: TrainConfig,
    images: np.ndarray,
    labels: np.ndarray,
    weights: torch.Tensor | None,
    step: int,
    total: int,
) -> tuple[float, float]:
    """One step on the batch that (seed, step) alone determine; returns (loss, learning rate)."""
    steps_per_epoch = math.ceil(len(images) / config.batch_size)
    rng = np.random.default_rng([config.seed, step])
    epoch, offset = divmod(step, steps_per_epoch)
    order = np.random.default_rng([config.seed, epoch]).permutation(len(images))
    idx = order[offset * config.batch_size : (offset + 1) * config.batch_size]
    if len(idx) == 1:  # BatchNorm cannot train on one frame: borrow the epoch's first
        idx = np.append(idx, order[0])
    x, y = augment_batch(images[idx], labels[idx], config.augment, rng)
    lr = config.lr * (1 - step / total) ** config.poly_power
    for group in optimizer.param_groups:
        group["lr"] = lr
    model.train()
    loss = F.cross_entropy(model(x), y, weight=weights)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item(), lr


def _final_metrics(
    model: CMSNet, data: KaminoSet, size: tuple[int, int], val: Split
) -> dict[str, Any]:
    """The finished network's scores on val and test, as the checkpoint's sidecar records them."""
    model.output = "softmax"
    model.eval()
    predictor = {"model": TorchPredictor(model)}
    test = load_frames(data.split("test"), size)
    return {
        name: evaluate(predictor, frames, images, labels, CLASSES)["model"].to_dict()
        for name, (frames, images, labels) in (("val", val), ("test", test))
    }


def _validate(model: CMSNet, frames: list[Frame], images: np.ndarray, labels: np.ndarray) -> float:
    """Validation mIoU in the middle of training (no bar of its own: the training bar is live)."""
    model.output = "argmax"
    scored = evaluate(
        {"model": TorchPredictor(model)}, frames, images, labels, CLASSES, progress=False
    )
    model.output = "logits"
    return float(scored["model"].overall.miou or 0.0)
