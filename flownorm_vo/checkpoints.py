"""Torch checkpoints shared by the flow network and the feature network: the learning-rate
schedule of both trainings, atomic checkpoint writes, and loading shipped weights with a
one-line error naming the file.

A checkpoint is a dict ``{"model": state_dict, "optimizer": …, "network": layout dict,
"card": …, …}``; ``card.json`` beside a weights file extends its card.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from flownorm_vo.errors import InputError


def lr_at(base_lr: float, milestones: Sequence[int], warmup: int, it: int) -> float:
    """Step schedule: halved at every milestone passed, linear warm-up over ``warmup``."""
    lr = base_lr * (0.5 ** sum(it >= m for m in milestones))
    if warmup and it < warmup:
        lr *= (it + 1) / warmup
    return lr


def save_checkpoint(path: Path, model: Any, opt: torch.optim.Optimizer | None,
                    state: dict[str, Any]) -> None:
    """Atomic torch.save of model/optimizer state plus ``model.config`` (the layout) and
    ``state``."""
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(),
                "optimizer": None if opt is None else opt.state_dict(),
                "network": model.config.to_dict(), **state}, tmp)
    tmp.replace(path)


def load_weights(path: Path, build: Callable[[dict[str, Any]], torch.nn.Module], what: str,
                 bad: Callable[[Path, str], InputError]) -> tuple[Any, dict[str, Any]]:
    """Model (eval mode, float32) built by ``build(layout)`` and its card.

    A missing, corrupt or mismatching file raises ``bad(path, problem)``; an invalid
    ``card.json`` an InputError naming it and the line.
    """
    if not path.is_file():
        raise bad(path, f"{what} weights not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        model = build(ck["network"])
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    except Exception as exc:  # corrupt, truncated, wrong layout
        raise bad(path, f"cannot load {what} weights ({type(exc).__name__})") from exc
    model.eval()
    return model, weights_card(path, ck)


def weights_card(path: Path, ck: dict[str, Any] | None = None) -> dict[str, Any]:
    """The card of a weights file: the one saved in it (``ck``, loaded when not given)
    extended by ``card.json`` beside it; an invalid ``card.json`` raises an InputError
    naming it and the line."""
    if ck is None:
        ck = torch.load(path, map_location="cpu", weights_only=True) if path.is_file() else {}
    card: dict[str, Any] = dict(ck.get("card", {}))
    card_path = path.with_name("card.json")
    if card_path.is_file():
        try:
            card.update(json.loads(card_path.read_text()))
        except json.JSONDecodeError as exc:
            raise InputError(card_path, f"invalid JSON ({exc.msg})", line=exc.lineno) from exc
    return card
