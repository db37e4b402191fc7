"""The one recovery fine-tune, after a lossy step (prune, block/branch removal, output stride).

``distill`` trains the changed network to reproduce the logits of the network as the checkpoint
held it (``ctx.reference``, which the pipeline keeps unmodified for the accuracy comparison
anyway): KL divergence of temperature-softened class distributions, optionally mixed with the
labels' cross-entropy (``alpha``). The teacher labels every pixel of every augmented crop, so no
annotation limits it. ``labels`` trains on the ground truth alone.

The KL to the teacher and the label agreement with it are measured on held-out frames (``val``)
before and after every epoch; with ``keep_best`` the epoch closest to the teacher there is kept
(early stopping that never looks at the eval split). State is saved after every epoch, so an
interrupted run of the same recipe resumes at its last finished epoch.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch.optim.swa_utils import update_bn

from .bf16_kernels import in_fp32, wrong_bf16_convs
from .data.kamino import Frame, load_frames, normalise_batch, spread
from .data.sample import builtin_sample
from .errors import CmsnetError
from .models.cmsnet import CMSNet
from .progress import progress_bar
from .train import AugmentConfig, augment_batch

if TYPE_CHECKING:  # the steps package imports this module: no import back at run time
    from .steps.base import StepContext


#: the generator seed of a fine-tune's extra frames is this plus the recipe's seed: never the
#: built-in sample's own (0), so no extra frame is an eval frame of the recipe
GENERATED_SEED = 100


class FrameSelection(BaseModel):
    model_config = ConfigDict(extra="forbid")
    split: str = "train"
    count: int | None = Field(default=None, ge=1, description="at most this many (default: all)")


class TrainFrames(FrameSelection):
    """The fine-tune's own frames: a split of the recipe's data, plus generated ones.

    Distillation needs no annotation (the teacher labels every pixel), so a small train split can
    be extended with frames of the Kamino-format generator at the model's input size, seeded.
    """

    generated: int = Field(
        0, ge=0, description="extra generated frames (seed 100 + the recipe's seed)"
    )


class FinetuneOptions(BaseModel):
    """The fine-tune's options: the ``finetune`` step's config and ``output_stride.finetune``."""

    model_config = ConfigDict(extra="forbid")
    epochs: int | None = Field(None, ge=1, description="passes over the frames (default 1)")
    steps: int | None = Field(None, ge=1, description="optimizer steps instead of epochs")
    cpu_minutes: float | None = Field(
        None,
        gt=0,
        description="instead of epochs or steps: a budget of CPU minutes (all threads); the "
        "step count it buys is guessed from steps 3-5, then fixed at the end of the first epoch "
        "from what that epoch cost",
    )
    lr: float = Field(0.001, gt=0, description="peak rate, poly decay")
    warmup_steps: int = Field(
        0,
        ge=0,
        description="the rate rises linearly from lr/N to lr over the first N steps: a pruned "
        "network's first gradients are large, and without it SGD above 0.001 diverged",
    )
    max_grad_norm: float | None = Field(
        None, gt=0, description="clip the gradients' global L2 norm to this before each step"
    )
    optimizer: Literal["sgd", "adam"] = Field(
        "sgd",
        description="sgd (momentum 0.9) for recovery; adam for QAT, where weights, scales and "
        "zero points have gradients of very different sizes",
    )
    batch_size: int = Field(4, ge=1)
    targets: Literal["distill", "labels"] = Field(
        "distill", description="the unmodified network's logits (KL), or the ground truth"
    )
    temperature: float = Field(2.0, gt=0, description="softens both distributions (distill)")
    alpha: float = Field(0.0, ge=0, le=1, description="weight of the labels' CE (distill)")
    features: float = Field(
        0.0,
        ge=0,
        description="weight of feature distillation (distill): the MSE of the student's "
        "MobileNetV2 block outputs to the teacher's, each over the teacher's variance, added to "
        "the KL (blocks of another shape, as after an output-stride change, are skipped)",
    )
    frames: TrainFrames = TrainFrames()
    val: FrameSelection | None = Field(
        FrameSelection(split="val", count=8),
        description="held-out frames for KL/agreement with the teacher per epoch; null: none",
    )
    keep_best: bool = Field(False, description="keep the epoch with the lowest val KL")
    crop: tuple[int, int] | None = Field(
        (241, 385), description="training crop (h, w); null: whole frames"
    )
    cutmix: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="share of each batch's crops that get a box of another crop pasted in "
        "(CutMix): the teacher labels the mixed crop, so the student is matched to it on "
        "scenes no frame holds; 0: off",
    )
    recalibrate_bn: int = Field(
        0, ge=0, description="batches of train crops that re-estimate BN statistics first (0: off)"
    )
    precision: Literal["fp32", "bf16", "auto"] = Field(
        "fp32",
        description="bf16: the training passes of student and teacher autocast to bfloat16 in "
        "channels-last layout (weights, optimizer, losses and the val check stay FP32): on a "
        "CPU with native bf16 (AVX-512 BF16, AMX) a step costs less (pruned CM3 on a Zen 5: "
        "0.45 CPU s against 0.83), so a CPU budget buys more steps; slower than fp32 where the "
        "CPU has none. Each conv is first checked against fp32 at its training shape, and those "
        "this CPU's bf16 kernels get wrong (dilated depthwise convs at OS8 on a Zen 5) compute "
        "in fp32 (report: bf16_wrong_convs_in_fp32). auto: bf16 where the CPU has it, else fp32 "
        "(the report says which ran)",
    )

    @model_validator(mode="after")
    def _one_length(self) -> FinetuneOptions:
        if sum(x is not None for x in (self.epochs, self.steps, self.cpu_minutes)) > 1:
            raise ValueError("give one of epochs, steps or cpu_minutes")
        if self.keep_best and self.val is None:
            raise ValueError("keep_best needs val frames")
        return self


def _logits(model: CMSNet, x: torch.Tensor, size: torch.Size | None = None) -> torch.Tensor:
    y = model.logits(x)
    return (
        y if size is None or y.shape[-2:] == size else F.interpolate(y, size=size, mode="bilinear")
    )


def kl_to_teacher(
    student: torch.Tensor, teacher: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """Mean per-pixel KL(teacher ‖ student) of softened distributions, scaled by T² (Hinton)."""
    t = F.log_softmax(teacher / temperature, dim=1)
    s = F.log_softmax(student / temperature, dim=1)
    return F.kl_div(s, t, log_target=True, reduction="none").sum(1).mean() * temperature**2


@torch.no_grad()
def agreement_with_teacher(model: CMSNet, teacher: CMSNet, images: np.ndarray) -> dict[str, float]:
    """KL (T = 1) and share of equal labels between the student and the teacher, frame by frame."""
    model.eval()
    kl, same = 0.0, 0.0
    for i in range(len(images)):
        x = torch.from_numpy(normalise_batch(images[i : i + 1]))
        s = model.logits(x)
        t = _logits(teacher, x, s.shape[-2:])
        kl += float(kl_to_teacher(s, t))
        same += float((s.argmax(1) == t.argmax(1)).float().mean())
    return {"kl": kl / len(images), "agreement": same / len(images)}


class _Resume:
    """The fine-tune's state at its last finished epoch, in ``ctx.resume_dir``.

    The file is named by a hash of the options, the seed, the frames (data root and names) and
    the exact student and teacher weights the fine-tune starts from, so a rerun of the same
    recipe picks it up and any change upstream (another checkpoint, prune ratio, lr) starts
    afresh. Every step draws its batch
    from ``(seed, step)`` and the optimizer's momentum is saved with the weights, so a resumed
    run ends where an uninterrupted one would.
    """

    def __init__(self, ctx: StepContext, config: FinetuneOptions, frames: list[Frame]) -> None:
        self.path: Path | None = None
        if ctx.resume_dir is None:
            return
        names = "|".join(str(f.path) for f in frames)
        digest = hashlib.sha256(f"{config.model_dump_json()}|{ctx.seed}|{names}".encode())
        for net in (ctx.model, ctx.reference):
            for name, tensor in net.state_dict().items():
                digest.update(name.encode())
                digest.update(tensor.detach().contiguous().numpy().tobytes())
        self.path = ctx.resume_dir / f"finetune-{digest.hexdigest()[:16]}.pt"

    def load(self) -> dict[str, Any] | None:
        if self.path is None or not self.path.is_file():
            return None
        try:
            return cast(dict[str, Any], torch.load(self.path, weights_only=True))
        except Exception:  # a file cut short by a kill mid-write cannot happen (atomic), but
            return None  # an unreadable one is only lost progress: start afresh

    def save(self, state: dict[str, Any]) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.path)


@dataclass
class _Run:
    """What every phase of one fine-tune reads."""

    ctx: StepContext
    config: FinetuneOptions
    frames: list[Frame]
    images: np.ndarray
    labels: np.ndarray
    val_images: np.ndarray | None
    val_frames: list[str]  # root-relative, for the report: early stopping is fitted on them
    optimizer: torch.optim.Optimizer
    augment: AugmentConfig
    per_epoch: int
    total: int | None  # None: a CPU budget, until its first steps are timed
    resume: _Resume
    bf16: bool  # the precision asked, resolved on this CPU
    fp32_convs: dict[str, list[str]] = field(default_factory=dict)  # in bf16: those kept fp32


def finetune(ctx: StepContext, config: FinetuneOptions) -> dict[str, Any]:
    """Fine-tune ``ctx.model`` in place; returns the numbers for the report.

    The phases: the frames, a fresh start (or the saved state of an interrupted run), the
    training loop (state saved after every epoch), and the kept epoch with its record.
    """
    run = _prepare(ctx, config)
    threads = torch.get_num_threads()
    torch.set_num_threads(ctx.threads)
    try:
        state = _start(run)
        resumed_from = state["step"]
        with _bf16_passes(run):
            diverged, loss = _train(run, state)
    finally:
        torch.set_num_threads(threads)
        ctx.model.eval()
    return _finish(run, state, resumed_from, diverged, loss)


@contextmanager
def _bf16_passes(run: _Run) -> Iterator[None]:
    """Student and teacher in channels-last for bf16 training (oneDNN's fast bf16 convs want
    it), the convs this CPU's bf16 kernels get wrong in fp32 (docs: bf16_kernels), and back
    to the standard layout after: export and the steps after it expect that."""
    if not run.bf16:
        yield
        return
    if not native_bf16():
        run.ctx.log("warning: finetune.precision bf16 on a CPU without native bf16: slower")
    roles = {"student": run.ctx.model, "teacher": run.ctx.reference}
    x = _batch(run, 0)[0].contiguous(memory_format=torch.channels_last)
    with ExitStack() as stack:
        for role, model in roles.items():
            model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            stack.callback(_contiguous, model)
            wrong = run.fp32_convs[role] = wrong_bf16_convs(model, x)
            if wrong:
                run.ctx.log(
                    f"fine-tune: {len(wrong)} of the {role}'s convs get wrong bf16 results from "
                    f"this CPU's kernels at {tuple(x.shape)} and run in fp32: {', '.join(wrong)}"
                )
            stack.enter_context(in_fp32(model, wrong))
        yield


def _contiguous(model: CMSNet) -> None:
    model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]


def _batch(run: _Run, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Step ``step``'s batch, drawn from ``(seed, step)`` so that a resumed run draws the same."""
    rng = np.random.default_rng([run.ctx.seed, step])
    size = max(2, min(run.config.batch_size, len(run.images)))
    idx = rng.choice(len(run.images), size=size, replace=False)
    return augment_batch(run.images[idx], run.labels[idx], run.augment, rng)


def _selected(ctx: StepContext, selection: FrameSelection) -> list[Frame]:
    """The selection's frames, spread over its split when it takes fewer than all."""
    frames = ctx.data.split(selection.split)
    return spread(frames, selection.count) if selection.count else frames


def held_out(ctx: StepContext, config: FinetuneOptions) -> tuple[list[Frame], np.ndarray | None]:
    """The val frames the fine-tune measures itself on (and ``keep_best`` picks by), loaded:
    also what QAT measures its written file on, so the two figures share their frames."""
    if config.val is None:
        return [], None
    frames, images, _ = ctx.load(_selected(ctx, config.val))
    return frames, images


def _prepare(ctx: StepContext, config: FinetuneOptions) -> _Run:
    """The training frames (a split, plus generated ones), the val frames, the optimizer."""
    frames, images, labels = ctx.load(_selected(ctx, config.frames))
    if config.frames.generated:
        extra = builtin_sample(
            config.frames.generated, GENERATED_SEED + ctx.seed, ctx.input_size
        ).frames
        extra, more, more_labels = load_frames(extra, ctx.input_size)
        frames = [*frames, *extra]
        images, labels = np.concatenate([images, more]), np.concatenate([labels, more_labels])
    if len(images) < 2:
        raise CmsnetError(f"fine-tuning needs at least 2 usable {config.frames.split} frames")
    val_frames, val_images = held_out(ctx, config)
    per_epoch = math.ceil(len(images) / config.batch_size)
    parameters = ctx.model.parameters()
    optimizer: torch.optim.Optimizer = (
        torch.optim.Adam(parameters, lr=config.lr)
        if config.optimizer == "adam"
        else torch.optim.SGD(parameters, lr=config.lr, momentum=0.9)
    )
    return _Run(
        ctx,
        config,
        frames,
        images,
        labels,
        val_images,
        [f.rel for f in val_frames],
        optimizer,
        AugmentConfig.model_validate({"crop": config.crop, "cutmix": config.cutmix}),
        per_epoch,
        None if config.cpu_minutes else config.steps or (config.epochs or 1) * per_epoch,
        _Resume(ctx, config, frames),
        config.precision == "bf16" or (config.precision == "auto" and native_bf16()),
    )


def native_bf16() -> bool:
    """Whether this CPU computes bf16 convs natively (oneDNN's own check: AVX-512 BF16 or AMX)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _start(run: _Run) -> dict[str, Any]:
    """The state of an interrupted run of the same fine-tune, or a fresh one (BN recalibrated
    if asked, and the distance to the teacher before any training as epoch 0)."""
    ctx, config, model = run.ctx, run.config, run.ctx.model
    state = run.resume.load()
    if state is not None:
        model.load_state_dict(state["model"])
        run.optimizer.load_state_dict(state["optimizer"])
        run.total = state.get("total", run.total)  # a CPU budget's steps, as first measured
        ctx.log(f"fine-tune: resumed at step {state['step']} of {run.total} ({run.resume.path})")
        return state
    if config.recalibrate_bn:
        # BN's statistics are the frames' as inference sees them, never mixed ones
        unmixed = run.augment.model_copy(update={"cutmix": 0.0})
        recalibrate_batchnorm(model, run.images, unmixed, config, ctx.seed)
    history = (
        [{"epoch": 0, **agreement_with_teacher(model, ctx.reference.eval(), run.val_images)}]
        if run.val_images is not None
        else []
    )
    return {
        "step": 0,
        "total": run.total,
        "history": history,
        "epoch_seconds": [],
        "wall": 0.0,
        "cpu": 0.0,
        "best_kl": history[0]["kl"] if config.keep_best else None,
        "best": copy.deepcopy(model.state_dict()) if config.keep_best else None,
    }


def _train(run: _Run, state: dict[str, Any]) -> tuple[int | None, torch.Tensor]:
    """The steps left, each batch drawn from ``(seed, step)``; returns the step a non-finite
    loss stopped it at (None if none) and the last loss."""
    ctx, config = run.ctx, run.config
    model, teacher = ctx.model, ctx.reference.eval()
    clock = {"wall": time.perf_counter(), "cpu": time.process_time()}
    clock["epoch"] = clock["wall"]
    loss = torch.zeros(())
    step = probe_from = state["step"]
    probe_cpu = [clock["cpu"]]  # epochs reset clock["cpu"]; the probe keeps its own starts
    with progress_bar() as bar:
        task = bar.add_task("fine-tuning", total=run.total, completed=step, info="")
        while run.total is None or step < run.total:
            x, y = _batch(run, step)
            decay = (1 - step / run.total) ** 0.9 if run.total else 1.0  # the budget's probe
            if config.warmup_steps:
                decay *= min(1.0, (step + 1) / config.warmup_steps)
            for group in run.optimizer.param_groups:
                group["lr"] = config.lr * decay
            loss = _loss(config, model, teacher, x, y, run.bf16)
            if not torch.isfinite(loss):  # every later step would be NaN too: stop here
                return step + 1, loss
            run.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            run.optimizer.step()
            step += 1
            bar.update(task, advance=1, info=f"loss {loss.item():.4f}")
            if run.total is None and step == probe_from + BUDGET_WARMUP_STEPS:
                probe_cpu.append(time.process_time())
            if run.total is None and step == probe_from + BUDGET_WARMUP_STEPS + BUDGET_PROBE_STEPS:
                now = time.process_time()
                per_step = (now - probe_cpu[1]) / BUDGET_PROBE_STEPS
                warmup = probe_cpu[1] - probe_cpu[0] - BUDGET_WARMUP_STEPS * per_step
                state["warmup_extra"] = max(0.0, warmup)
                run.total = state["total"] = max(step, _budget_steps(run, per_step, state))
                bar.update(task, total=run.total)
            if step % run.per_epoch == 0 or step == run.total:
                _end_of_epoch(run, state, step, loss, clock)
                bar.update(task, total=run.total)
    return None, loss


#: steps a CPU budget runs before timing any: the first ones pay for creating oneDNN's kernels
#: (a bf16 step the most), a one-off cost a per-step figure must not multiply
BUDGET_WARMUP_STEPS = 2
#: steps then timed to give a CPU budget a provisional step count (trained at the starting
#: rate), which the first epoch's own cost then replaces
BUDGET_PROBE_STEPS = 3


def _budget_steps(run: _Run, per_step: float, state: dict[str, Any]) -> int:
    """The steps ``cpu_minutes`` buys at the probe's CPU seconds per step, less the warm-up
    steps' one-off extra and what measuring val after each epoch costs (an epoch's share of it,
    estimated as one step per val frame): provisional, so that the rate's decay has a length
    from the start; three steps read one network's cost anywhere from 0.45 to 0.65 CPU s."""
    assert run.config.cpu_minutes is not None
    per_step = max(per_step, 1e-6)
    val_count = 0 if run.val_images is None else len(run.val_images)
    per_epoch_cpu = per_step * (run.per_epoch + val_count)
    epochs = max(0.0, run.config.cpu_minutes * 60 - state["warmup_extra"]) / per_epoch_cpu
    first = BUDGET_WARMUP_STEPS + BUDGET_PROBE_STEPS
    steps = max(first, int(epochs * run.per_epoch))
    run.ctx.log(
        f"fine-tune: {run.config.cpu_minutes:g} CPU min buys {steps} steps for now "
        f"({per_step:.2f} CPU s each, measured on steps {BUDGET_WARMUP_STEPS + 1}–{first}; "
        f"the first {BUDGET_WARMUP_STEPS} cost {state['warmup_extra']:.1f} CPU s more)"
    )
    state["retimed"] = False
    return steps


def _retime(run: _Run, state: dict[str, Any], steps_done: int) -> None:
    """Fix a CPU budget's step count for good at the end of the first epoch after the probe:
    what is left of the budget at what that epoch cost a step, its val check included and the
    warm-up's one-off extra not. Fixed from then on and saved, so a resumed run keeps it."""
    assert run.config.cpu_minutes is not None
    spent = state["cpu"]
    per_step = max(spent - state["warmup_extra"], 1e-6) / steps_done
    more = int(max(0.0, run.config.cpu_minutes * 60 - spent) / per_step)
    provisional, run.total = run.total, steps_done + more
    state.update(total=run.total, retimed=True)
    run.ctx.log(
        f"fine-tune: re-timed on its first {steps_done} steps: {per_step:.2f} CPU s each with "
        f"the val check, so {run.total} steps in all (the probe said {provisional})"
    )


def _end_of_epoch(
    run: _Run, state: dict[str, Any], steps_done: int, loss: torch.Tensor, clock: dict[str, float]
) -> None:
    """Time the epoch, measure it on val (keeping the best), save the state to resume from."""
    model = run.ctx.model
    now = time.perf_counter()
    state["epoch_seconds"].append(round(now - clock["epoch"], 2))
    clock["epoch"] = now
    if run.val_images is not None:
        row = agreement_with_teacher(model, run.ctx.reference.eval(), run.val_images)
        state["history"].append({"epoch": len(state["epoch_seconds"]), **row})
        if state["best"] is not None and row["kl"] < state["best_kl"]:
            state["best_kl"] = row["kl"]
            state["best"] = copy.deepcopy(model.state_dict())
    done = time.perf_counter()
    state.update(
        step=steps_done,
        model=model.state_dict(),
        optimizer=run.optimizer.state_dict(),
        wall=state["wall"] + done - clock["wall"],
        cpu=state["cpu"] + time.process_time() - clock["cpu"],
        final_loss=float(loss.detach()),
    )
    clock["wall"], clock["cpu"] = done, time.process_time()
    if state.get("retimed") is False:
        _retime(run, state, steps_done)
    # the last epoch too: a run that fails after the fine-tune (an INT8 budget not met) is
    # rerun with other quantize options, not another fine-tune
    run.resume.save(state)


def _finish(
    run: _Run,
    state: dict[str, Any],
    resumed_from: int,
    diverged: int | None,
    loss: torch.Tensor,
) -> dict[str, Any]:
    """Keep the best epoch (or say why the run stopped), and the record for the report."""
    ctx, config = run.ctx, run.config
    if diverged is not None:
        what = f"fine-tune diverged at step {diverged} of {run.total} (loss {loss.item()})"
        if state["best"] is None:
            raise CmsnetError(f"{what}; lower finetune.lr (now {config.lr}) or use keep_best")
        ctx.log(f"warning: {what}; keeping the epoch closest to the teacher")
        ctx.notes.append(f"{what}: the epoch closest to the teacher on val was kept")
    if state["best"] is not None:
        ctx.model.load_state_dict(state["best"])
    history = state["history"]
    return {
        "frames": len(run.frames),
        "generated_frames": config.frames.generated,
        "split": config.frames.split,
        "steps": run.total,
        "cpu_minutes_budget": config.cpu_minutes,
        "precision": "bf16" if run.bf16 else "fp32",
        "bf16_wrong_convs_in_fp32": run.fp32_convs.get("student", []),
        "resumed_from_step": resumed_from,
        "diverged_at_step": diverged,
        "targets": config.targets,
        "final_loss": (
            float(loss.detach()) if (run.total or 0) > resumed_from else state["final_loss"]
        ),
        "epoch_seconds": state["epoch_seconds"],
        "wall_seconds": round(state["wall"], 1),
        "cpu_seconds": round(state["cpu"], 1),
        "threads": ctx.threads,
        "val": history,
        "val_frames": run.val_frames,
        "kept_epoch": (
            min(history, key=lambda r: r["kl"])["epoch"]
            if state["best"] is not None
            else len(state["epoch_seconds"])
        ),
    }


def recalibrate_batchnorm(
    model: CMSNet,
    images: np.ndarray,
    augment: AugmentConfig,
    config: FinetuneOptions,
    seed: int,
) -> None:
    """Re-estimate every BatchNorm's running statistics on augmented train crops, weights fixed.

    Pruning a layer's output channels also removes inputs of the layer after it, whose
    pre-activations then no longer have the mean and variance its BN recorded; the training below
    keeps BN frozen, so without this it would start from (and adapt to) stale statistics. PyTorch's
    ``update_bn`` (the SWA utility) does the re-estimation: a cumulative average over
    ``recalibrate_bn`` batches, in train mode.
    """
    size = max(2, min(config.batch_size, len(images)))

    def batches() -> Iterator[torch.Tensor]:
        for i in range(config.recalibrate_bn):
            rng = np.random.default_rng([seed, 1 << 20, i])  # apart from the training's draws
            idx = rng.choice(len(images), size=size, replace=False)
            yield augment_batch(
                images[idx], np.zeros(images[idx].shape[:3], np.uint8), augment, rng
            )[0]

    update_bn(batches(), model)
    model.eval()


def _loss(
    config: FinetuneOptions,
    model: CMSNet,
    teacher: CMSNet,
    x: torch.Tensor,
    y: torch.Tensor,
    bf16: bool = False,
) -> torch.Tensor:
    """Distillation (KL to the teacher's softened logits, optionally mixed with the labels'
    cross-entropy by ``alpha``), or the labels alone; the passes in bf16 if asked."""
    # BN frozen (eval mode): batch statistics of a few crops are noisier than the
    # checkpoint's running ones, and train-mode BN drifted a tiny net away from its teacher
    model.eval()
    if bf16:
        x = x.contiguous(memory_format=torch.channels_last)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    with autocast, _block_outputs(model, config.features > 0) as mine:
        student = model.logits(x).float()
    if config.targets != "distill":
        return _label_loss(student, y)
    with torch.no_grad(), autocast, _block_outputs(teacher, config.features > 0) as theirs:
        target = _logits(teacher, x, student.shape[-2:]).float()
    loss = (1 - config.alpha) * kl_to_teacher(student, target, config.temperature)
    if config.alpha:
        loss = loss + config.alpha * _label_loss(student, y)
    if config.features:
        loss = loss + config.features * feature_loss(mine, theirs)
    return loss


@contextmanager
def _block_outputs(model: CMSNet, wanted: bool) -> Iterator[list[torch.Tensor]]:
    """The outputs of the backbone's blocks in one forward pass (nothing when not ``wanted``)."""
    seen: list[torch.Tensor] = []
    blocks = getattr(model.backbone, "blocks", []) if wanted else []
    handles = [b.register_forward_hook(lambda _m, _a, out: seen.append(out)) for b in blocks]
    try:
        yield seen
    finally:
        for handle in handles:
            handle.remove()


def feature_loss(student: list[torch.Tensor], teacher: list[torch.Tensor]) -> torch.Tensor:
    """Mean over the blocks of the same shape of MSE(student, teacher) / var(teacher): each
    block weighs alike whatever its scale. Block outputs are never pruned, so they pair up."""
    pairs = [(s, t) for s, t in zip(student, teacher, strict=False) if s.shape == t.shape]
    if not pairs:
        raise CmsnetError(
            "finetune.features: no block output of the student has the teacher's shape"
        )
    terms = [F.mse_loss(s.float(), t.float()) / t.float().var().clamp(min=1e-8) for s, t in pairs]
    return torch.stack(terms).mean()


def _label_loss(student: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy at the labels' resolution (the logits are upsampled as at inference)."""
    return F.cross_entropy(F.interpolate(student, size=labels.shape[-2:], mode="bilinear"), labels)
