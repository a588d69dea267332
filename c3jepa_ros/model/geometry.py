"""Where a bound object sits in a view, as an embedding added to its token.

In encoder 810d2ada (no geometry) the fused target token barely follows the image motion
that the vehicle's thrust gives the target, while the target's slot mask does (+0.013
against +0.38 R^2 in the front view; ENCODER.md (h)). Invariant Slot Attention (Biza et
al., 2023) gives each slot an explicit position and scale read from its attention mask;
this module does the same for the two bound objects, per view:

    moments of the object's slot mask over the patch grid (mass, centroid row/column,
    spread row/column) -> Fourier features of the centroid, gated by the mass so an
    object a view does not see adds nothing -> an embedding of the token's width.

Two kinds (``model.geometry``):

- ``moments``: a learned MLP of these features added to each per-view object token
  before fusion (zero effect on the loss at first; L_merge decides how much it keeps).
  Fine-tuned from the shipped encoder it stayed at about 1/60 of the tokens' variance and
  the fused target token still did not follow thrust (ENCODER.md (h)).
- ``code``: a fixed (seeded, not trained) random projection per view of the same
  features, summed over the views allowed into fusion and added to the fused token, at a
  set per-dimension scale. Like a transformer's sinusoidal position encoding it cannot be
  trained away, so the state carries where each bound object is in every camera that sees
  it, and a predictor of the state has to predict where thrust moves it.

The mask is detached: the geometry is read from the binding, not trained through it, so
L_merge cannot reshape the slot masks to suit the embedding. The held-out view v* is left
out of fusion as before, so its geometry never reaches the merge target.
"""

from __future__ import annotations

import math

import torch
from torch import nn

GEOMETRY_KINDS = ("none", "moments", "code")
FREQUENCIES = 4  # moments: centroid Fourier octaves pi * 2^k, k = 0..3 (about one patch at 12x12 at the top)
# code: two low octaves, pi/2 and pi, so the code stays close to linear in the centroid and a
# small motion of the object is a small, predictable move of the token.
CODE_OCTAVES, CODE_BASE = 2, math.pi / 2


def mask_moments(mask: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Soft masks [..., P] over a row-major ``grid`` -> [..., 5]: mass (fraction of patches),
    centroid row and column in [-1, 1], spread (standard deviation) row and column."""
    h, w = grid
    rows = torch.linspace(-1.0, 1.0, h, device=mask.device).repeat_interleave(w)  # [P]
    cols = torch.linspace(-1.0, 1.0, w, device=mask.device).repeat(h)  # [P]
    total = mask.sum(-1, keepdim=True)  # [..., 1]
    weights = mask / total.clamp_min(1e-6)  # [..., P]
    cy, cx = (weights * rows).sum(-1), (weights * cols).sum(-1)  # [...]
    sy = ((weights * (rows - cy.unsqueeze(-1)) ** 2).sum(-1) + 1e-6).sqrt()  # [...]
    sx = ((weights * (cols - cx.unsqueeze(-1)) ** 2).sum(-1) + 1e-6).sqrt()  # [...]
    return torch.stack([total.squeeze(-1) / mask.shape[-1], cy, cx, sy, sx], dim=-1)  # [..., 5]


def num_features(octaves: int) -> int:
    return 4 * octaves + 3  # sin/cos of 2 centroids per octave, plus mass and 2 spreads


def geometry_features(mask: torch.Tensor, grid: tuple[int, int], octaves: int = FREQUENCIES,
                      base: float = math.pi) -> torch.Tensor:
    """Object masks [..., O, P] -> [..., O, 4F + 3]: gated centroid Fourier features at
    ``base * 2^k`` (k < ``octaves``), sqrt mass, gated spreads."""
    freqs = base * 2.0 ** torch.arange(octaves, device=mask.device, dtype=mask.dtype)  # [F]
    m = mask_moments(mask, grid)  # [..., O, 5]
    # Gate: full once the object holds about two patches' worth of the view; a view that
    # does not see it gives a centroid of noise, which must not move the token.
    seen = (m[..., :1] * mask.shape[-1] / 2.0).clamp(0.0, 1.0)  # [..., O, 1]
    angles = m[..., 1:3, None] * freqs  # [..., O, 2, F]
    fourier = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)  # [..., O, 4F]
    return torch.cat([fourier * seen, m[..., :1].sqrt(), m[..., 3:] * seen], dim=-1)  # [..., O, 4F + 3]


class GeometryEmbedding(nn.Module):
    """``moments``: object slot masks [N, O, P] -> learned geometry embeddings [N, O, D]."""

    def __init__(self, grid: tuple[int, int], token_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.grid = grid
        self.mlp = nn.Sequential(nn.Linear(num_features(FREQUENCIES), hidden), nn.GELU(), nn.Linear(hidden, token_dim))

    def features(self, mask: torch.Tensor) -> torch.Tensor:
        """[N, O, P] -> the MLP's input [N, O, 4F + 3]."""
        return geometry_features(mask, self.grid)

    def forward(self, mask: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.features(mask.detach()))  # [N, O, D]


class GeometryCode(nn.Module):
    """``code``: object masks [B, V, O, P] of the views allowed into fusion -> a fixed code [B, O, D].

    The projection is a persistent buffer drawn from ``seed`` (so it is in the checkpoint
    and its shape is checked on load), scaled so that a fully seen object's code has about
    ``scale`` standard deviation per dimension from each view."""

    def __init__(self, grid: tuple[int, int], token_dim: int, num_views: int, scale: float, seed: int = 0) -> None:
        super().__init__()
        self.grid = grid
        gen = torch.Generator().manual_seed(seed)
        g = num_features(CODE_OCTAVES)
        proj = torch.randn(num_views, g, token_dim, generator=gen)  # [V, G, D]
        # Each feature's second moment is about 1/2 (sin, cos); G of them give variance G/2.
        self.register_buffer("proj", proj * scale / math.sqrt(g / 2.0))

    def forward(self, masks: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        f = geometry_features(masks.detach(), self.grid, CODE_OCTAVES, CODE_BASE)  # [B, V, O, G]
        code = torch.einsum("bvog,vgd->bvod", f, self.proj)  # [B, V, O, D]
        return (code * allowed[:, :, None, None].to(code.dtype)).sum(dim=1)  # [B, O, D]


def object_masks(attn: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
    """Slot masks [N, K, P] and object slot indices [N, O] -> the objects' masks [N, O, P]."""
    return torch.gather(attn, 1, obj_index.unsqueeze(-1).expand(-1, -1, attn.shape[-1]))


def geometry_or_none(kind: str, grid: tuple[int, int], token_dim: int, num_views: int,
                     scale: float) -> GeometryEmbedding | GeometryCode | None:
    if kind not in GEOMETRY_KINDS:
        raise ValueError(f"geometry must be one of {GEOMETRY_KINDS}, got {kind!r}")
    if kind == "moments":
        return GeometryEmbedding(grid, token_dim)
    return GeometryCode(grid, token_dim, num_views, scale) if kind == "code" else None

