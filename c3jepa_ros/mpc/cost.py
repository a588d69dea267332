"""MPC cost of rolled-out candidates; every term is returned separately.

Terms (each ``[N]``, lower is better):

- ``target`` / ``gripper``: latent distance of the predicted target and gripper tokens to the
  goal state's, per-dimension mean squared error in the predictor's normalised token space
  (``token_scale`` [5, 1]: so the two slots are weighed alike whatever their raw scale),
  averaged over the horizon with step weights rising linearly to the terminal step
  (``terminal_only`` uses the last step alone).
- ``effort``: mean squared command over steps and channels.
- ``smoothness``: mean squared step-to-step change, the first step measured from the current
  command.

``total = sum(weights[name] * term)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

COST_NAMES = ("target", "gripper", "effort", "smoothness")
TARGET_SLOT, GRIPPER_SLOT = 0, 1


@dataclass
class CostConfig:
    weights: dict[str, float] = field(default_factory=lambda: {"target": 1.0, "gripper": 1.0, "effort": 0.01,
                                                               "smoothness": 0.05})
    terminal_only: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.weights) - set(COST_NAMES)
        if unknown:
            raise ValueError(f"unknown cost term(s) {sorted(unknown)}; known: {list(COST_NAMES)}")
        self.weights = {k: float(self.weights.get(k, 0.0)) for k in COST_NAMES}


def cost_terms(pred: Tensor, goal: Tensor, commands: Tensor, current_cmd: Tensor,
               token_scale: Tensor | None = None, config: CostConfig | None = None) -> dict[str, Tensor]:
    """pred [N, F, 5, D], goal [5, D], commands [N, F, 18], current_cmd [18] -> {term: [N], "total": [N]}."""
    cfg = config or CostConfig()
    N, F = pred.shape[:2]
    if goal.shape != pred.shape[2:]:
        raise ValueError(f"goal {tuple(goal.shape)} does not match predicted states {tuple(pred.shape[2:])}")
    if commands.shape[:2] != (N, F):
        raise ValueError(f"commands {tuple(commands.shape)} do not match predictions [N={N}, F={F}]")
    scale = torch.ones(pred.shape[2], 1, dtype=pred.dtype) if token_scale is None else token_scale.to(pred.dtype)
    diff = (pred - goal) / scale  # [N, F, 5, D]
    per_step = diff.pow(2).mean(dim=-1)  # [N, F, 5]
    if cfg.terminal_only:
        w = torch.zeros(F, dtype=pred.dtype)
        w[-1] = 1.0
    else:
        w = torch.arange(1, F + 1, dtype=pred.dtype)
        w = w / w.sum()  # [F] rising to the terminal step
    slot_cost = torch.einsum("nfk,f->nk", per_step, w)  # [N, 5]
    prev = torch.cat([current_cmd.to(commands.dtype).expand(N, 1, -1), commands[:, :-1]], dim=1)  # [N, F, 18]
    terms = {
        "target": slot_cost[:, TARGET_SLOT],
        "gripper": slot_cost[:, GRIPPER_SLOT],
        "effort": commands.pow(2).mean(dim=(1, 2)),
        "smoothness": (commands - prev).pow(2).mean(dim=(1, 2)),
    }
    total = sum(cfg.weights[k] * terms[k] for k in COST_NAMES)
    if not bool(torch.isfinite(total).all()):
        bad = int((~torch.isfinite(total)).sum())
        raise FloatingPointError(f"MPC cost is non-finite for {bad} of {N} candidates (predictor output?)")
    terms["total"] = total
    return terms
