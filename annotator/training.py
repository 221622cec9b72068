"""The one training loop and mask loss of the project's models (the promptable segmenter and
VSCDNet): seeding, AdamW with a one-cycle schedule, gradient clipping at norm 1, validation every
``val_every`` steps (and at the last), keeping the best-validated state."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from tqdm import tqdm


def seed_everything(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    torch.set_num_threads(threads)


def bce_dice(logits: torch.Tensor, target: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """BCE-with-logits + soft Dice (smoothing 1), reduced over ``dims``: one value per item."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dims)
    prob = torch.sigmoid(logits)
    dice = 1 - (2 * (prob * target).sum(dims) + 1) / (prob.sum(dims) + target.sum(dims) + 1)
    return bce + dice


@dataclass
class FitResult:
    best: float = -1.0
    best_state: dict | None = None
    history: list[dict] = field(default_factory=list)


def fit(params: Iterable[torch.nn.Parameter], conf: dict, step: Callable[[], tuple[torch.Tensor, dict]],
        validate: Callable[[int], tuple[float, dict]], snapshot: Callable[[], dict], desc: str,
        progress: bool = True) -> FitResult:
    """``conf["iters"]`` steps of ``step()`` → (loss, figures for the progress bar); every
    ``conf["val_every"]`` steps ``validate(step)`` → (score, history record); the state
    ``snapshot()`` returns is kept whenever the score is the best so far. ``params``: parameters, or
    parameter groups (``{"params": [...], "lr": peak}``; without "lr", ``conf["lr"]``)."""
    params = list(params)
    groups = params if params and isinstance(params[0], dict) else [{"params": params}]
    groups = [dict(g, lr=g.get("lr", conf["lr"])) for g in groups]
    params = [p for g in groups for p in g["params"]]
    opt = torch.optim.AdamW(groups, lr=conf["lr"], weight_decay=conf["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, [g["lr"] for g in groups], total_steps=conf["iters"],
                                                pct_start=0.05)
    result = FitResult()
    bar = tqdm(range(1, conf["iters"] + 1), desc=desc, disable=not progress)
    for it in bar:
        loss, shown = step()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        bar.set_postfix(**shown)
        if it % conf["val_every"] == 0 or it == conf["iters"]:
            score, record = validate(it)
            result.history.append(record)
            if score > result.best:
                result.best, result.best_state = score, snapshot()
    return result
