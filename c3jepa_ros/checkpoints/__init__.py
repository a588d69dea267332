"""Shipped checkpoints (safetensors + JSON config). Each is reproduced by the command in
docs/RESULTS.md (per stage: docs/ENCODER.md, docs/PREDICTOR.md); ``default_stem(name)`` is what the nodes load when no path is given."""

from __future__ import annotations

from pathlib import Path

CHECKPOINT_DIR = Path(__file__).resolve().parent


def default_stem(name: str) -> Path:
    """Path stem of a shipped checkpoint (``encoder``, ``backbone``, ``predictor``)."""
    return CHECKPOINT_DIR / name
