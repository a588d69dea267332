"""The small backbone's optional weak-anchor head loss (c3jepa train backbone, anchor_weight > 0)."""

from __future__ import annotations

import torch

from c3jepa_ros.train.backbone import anchor_cross_entropy


def _onehot(labels: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.one_hot(labels, 4).float()  # [B, h, w, 4]


def test_anchor_loss_is_class_balanced_and_ignores_unweighted_patches():
    labels = torch.zeros(1, 4, 4, dtype=torch.long)
    labels[0, 0, 0] = 1  # a one-patch target among 15 background patches
    frac = _onehot(labels)
    perfect = (frac.permute(0, 3, 1, 2) * 20.0)  # logits [B, 4, h, w]
    ones = torch.ones(1, 4, 4)
    assert anchor_cross_entropy(perfect, frac, ones) < 1e-6
    # Getting only the single target patch wrong costs half the loss (two labels present),
    # not 1/16 of it as a plain per-patch mean would.
    wrong = perfect.clone()
    wrong[0, :, 0, 0] = torch.tensor([20.0, 0.0, 0.0, 0.0])
    loss = anchor_cross_entropy(wrong, frac, ones)
    assert abs(loss.item() - 10.0) < 0.1  # (20 + 0) / 2 labels
    # A zero weight (blanked patch) removes that patch, and its label with it.
    masked = ones.clone()
    masked[0, 0, 0] = 0.0
    assert anchor_cross_entropy(wrong, frac, masked) < 1e-6


def test_anchor_loss_gradient_reaches_the_logits():
    logits = torch.zeros(2, 4, 3, 3, requires_grad=True)
    frac = _onehot(torch.randint(0, 4, (2, 3, 3)))
    anchor_cross_entropy(logits, frac, torch.ones(2, 3, 3)).backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
