"""The one training loop: ``fit`` runs epochs of ``step`` functions and checkpoints every epoch.

A trainer supplies what differs (the model, its batches, its loss, its optimizer, where it writes);
``fit`` owns what does not: zero_grad / backward / gradient clipping / optimizer step, the learning
rate of each step, running means of the logged terms on a tqdm bar, the per-epoch history record
(with the process's peak memory, :func:`peak_memory_mb`), and the call that writes the epoch's
checkpoint (``bfr.runs.save_checkpoint``). Host training (``bfr.training.host``), repair training
(``bfr.training.repair``) and full fine-tuning (``bfr.training.finetune``) all run through it.
"""
from __future__ import annotations

import dataclasses
import resource
import sys
import time
from typing import Any, Callable, Iterable

import torch
from tqdm import tqdm

#: The fields of a history record besides the means of the logged terms.
RECORD_FIELDS = ("epoch", "step", "steps", "seconds", "cpu_seconds", "frames_per_s", "peak_rss_mb", "peak_cuda_mb")

#: ``step(batch) -> (loss to minimize, {name: scalar tensor to log})``.
Step = Callable[[Any], "tuple[torch.Tensor, dict[str, torch.Tensor]]"]


def peak_memory_mb() -> dict[str, float]:
    """The process's peak memory so far in MiB: ``peak_rss_mb``, the resident set size
    (``getrusage(RUSAGE_SELF).ru_maxrss``: the interpreter, data and every tensor on the CPU), and
    ``peak_cuda_mb`` (``torch.cuda.max_memory_allocated``) when CUDA is in use."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    out = {"peak_rss_mb": round(rss / (2 ** 20 if sys.platform == "darwin" else 2 ** 10), 1)}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated() / 2 ** 20, 1)
    return out


def memory_line(record: dict[str, Any]) -> str:
    """The peak memory of a history record as a log phrase: ``peak RSS 812.0 MiB[, CUDA 95.2 MiB]``."""
    cuda = f", CUDA {record['peak_cuda_mb']} MiB" if "peak_cuda_mb" in record else ""
    return f"peak RSS {record['peak_rss_mb']} MiB{cuda}"


@dataclasses.dataclass
class FitState:
    """Where a run stands: completed epochs, optimizer steps, and one history record per epoch."""

    epoch: int = 0
    step: int = 0
    history: list[dict[str, Any]] = dataclasses.field(default_factory=list)


def fit(
    state: FitState,
    epochs: int,
    batches: Callable[[int], Iterable[Any]],
    step: Step,
    optimizer: torch.optim.Optimizer,
    parameters: list[torch.nn.Parameter],
    end_epoch: Callable[[FitState, dict[str, Any]], None],
    *,
    grad_clip: float = 0.0,
    lr_at: Callable[[int], float] | None = None,
    max_steps: int = 0,
    train_mode: Callable[[], Any] | None = None,
    check_loss: Callable[[torch.Tensor, int], None] | None = None,
    steps_per_epoch: int | None = None,
    desc: str = "epoch",
    progress: bool = True,
) -> FitState:
    """Train from ``state.epoch`` up to ``epochs`` (or until ``max_steps`` optimizer steps).

    Args:
        state: updated in place (``epoch``, ``step``, ``history``) and returned.
        batches: ``batches(epoch)`` -> the epoch's batches, each passed to ``step``.
        step: the loss of one batch and the terms to log (their epoch means go into the history).
        parameters: the trainable parameters (their gradient norm is clipped to ``grad_clip`` when > 0).
        end_epoch: ``end_epoch(state, record)`` after each epoch, once ``record`` (``epoch``, ``step``,
            ``steps``, ``seconds`` of wall time, ``cpu_seconds`` of the process (all its threads; other jobs
            on the machine do not inflate it), ``frames_per_s`` when batches are lists, the peak memory of
            :func:`peak_memory_mb`, the term means) is in
            ``state.history``: validation, logging and the checkpoint. It may add fields to ``record``.
        lr_at: the learning rate of global step ``s`` for every parameter group (None: left as set).
        max_steps: stop after this many optimizer steps in all (0: no limit); the epoch in progress
            still ends with its record and ``end_epoch``.
        train_mode: called at the start of each epoch to put the model in training mode.
        check_loss: ``check_loss(loss, step)`` before each backward (e.g. ``bfr.runs.check_finite_loss``:
            it raises on a NaN / inf loss, so the weights and checkpoints stay the last good step's).
        steps_per_epoch: the progress bar's total when ``batches(epoch)`` has no length.
    """
    while state.epoch < epochs:
        epoch = state.epoch
        if train_mode is not None:
            train_mode()
        sums: dict[str, float] = {}
        steps = frames = 0
        t0, cpu0 = time.time(), time.process_time()
        bar = tqdm(batches(epoch), desc=f"{desc} {epoch + 1}/{epochs}", total=steps_per_epoch,
                   dynamic_ncols=True, disable=not progress)
        stop = False
        for batch in bar:
            postfix = {}
            if lr_at is not None:
                lr = lr_at(state.step)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                postfix["lr"] = f"{lr:.1e}"
            loss, terms = step(batch)
            if check_loss is not None:
                check_loss(loss, state.step)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(parameters, grad_clip)
            optimizer.step()
            state.step += 1
            steps += 1
            frames += len(batch) if isinstance(batch, (list, tuple)) else 0
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            bar.set_postfix({k: f"{v / steps:.3f}" for k, v in sums.items()} | postfix)
            if max_steps and state.step >= max_steps:
                stop = True
                break
        elapsed = time.time() - t0
        state.epoch = epoch + 1
        record: dict[str, Any] = {"epoch": state.epoch, "step": state.step, "steps": steps,
                                  "seconds": round(elapsed, 1), "cpu_seconds": round(time.process_time() - cpu0, 1)}
        if frames:
            record["frames_per_s"] = round(frames / max(elapsed, 1e-9), 2)
        record.update(peak_memory_mb())
        record.update({k: v / max(steps, 1) for k, v in sums.items()})
        state.history.append(record)
        end_epoch(state, record)
        if stop:
            break
    return state
