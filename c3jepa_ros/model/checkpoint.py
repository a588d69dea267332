"""Checkpoints as ``<stem>.safetensors`` + ``<stem>.json``; loading never executes code.

Shared by the encoder and the predictor. The JSON side file holds the model config,
the ``model_id`` (first 16 hex digits of the sha256 of the safetensors bytes, so the id
names exactly these weights) and any extra fields the caller passes (for predictors the
``encoder_model_id`` they were trained on).

API (fixed; other stages depend on it):
    save_checkpoint(path_stem, state_dict, config, extra=None) -> model_id
    load_checkpoint(path_stem, expected_config_keys=None) -> (state_dict, meta)
    check_state_dict(model, state_dict) -> None
    class CheckpointError(RuntimeError)
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save


class CheckpointError(RuntimeError):
    """A checkpoint is missing, garbled, or does not match the model it is loaded into."""


def _paths(path_stem: str | os.PathLike) -> tuple[Path, Path]:
    stem = Path(path_stem)
    # Accept a stem given with either suffix, a common slip on the command line.
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def model_id_of(data: bytes) -> str:
    """First 16 hex digits of the sha256 of the safetensors file bytes."""
    return hashlib.sha256(data).hexdigest()[:16]


def save_checkpoint(
    path_stem: str | os.PathLike,
    state_dict: Mapping[str, torch.Tensor],
    config: dict,
    extra: dict | None = None,
) -> str:
    """Write ``<stem>.safetensors`` and ``<stem>.json``; return the model id.

    Tensors are made contiguous CPU copies (shared storage, e.g. tied weights, is not
    allowed by safetensors). Both files are written to temporaries and renamed, so a
    crash mid-save never leaves a half-written checkpoint under the final name.
    """
    st_path, js_path = _paths(path_stem)
    st_path.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"state_dict entry {key!r} is {type(value).__name__}, not a tensor")
        tensors[key] = value.detach().to("cpu").contiguous().clone()
    data = st_save(tensors)
    model_id = model_id_of(data)
    meta: dict[str, Any] = {"config": config, "model_id": model_id}
    for key, value in (extra or {}).items():
        if key in ("config", "model_id"):
            raise CheckpointError(f"extra field {key!r} would overwrite a reserved checkpoint field")
        meta[key] = value
    try:
        text = json.dumps(meta, indent=2, sort_keys=True)
    except TypeError as exc:
        raise CheckpointError(f"checkpoint config/extra for {st_path} is not JSON-serialisable: {exc}") from exc
    tmp_st, tmp_js = st_path.with_suffix(".safetensors.tmp"), js_path.with_suffix(".json.tmp")
    tmp_st.write_bytes(data)
    tmp_js.write_text(text + "\n")
    os.replace(tmp_st, st_path)
    os.replace(tmp_js, js_path)
    return model_id


def load_checkpoint(
    path_stem: str | os.PathLike,
    expected_config_keys: Iterable[str] | None = None,
) -> tuple[dict[str, torch.Tensor], dict]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Returns ``(state_dict, meta)`` where ``meta`` is the JSON side file (``config``,
    ``model_id``, extras). Raises :class:`CheckpointError` when either file is missing
    or unreadable, when the stored model id does not match the weights (a file swapped or
    truncated), or when a key of ``expected_config_keys`` is absent from the config.
    """
    st_path, js_path = _paths(path_stem)
    for path in (st_path, js_path):
        if not path.is_file():
            raise CheckpointError(f"checkpoint file missing: {path}")
    try:
        meta = json.loads(js_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint metadata {js_path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict) or "model_id" not in meta:
        raise CheckpointError(f"checkpoint metadata {js_path} lacks a 'config' object or 'model_id'")
    data = st_path.read_bytes()
    try:
        state_dict = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint weights {st_path} are not a valid safetensors file: {exc}") from exc
    actual = model_id_of(data)
    if actual != meta["model_id"]:
        raise CheckpointError(
            f"checkpoint {st_path}: weights hash to model id {actual} but {js_path.name} says {meta['model_id']}"
        )
    missing = [k for k in (expected_config_keys or []) if k not in meta["config"]]
    if missing:
        raise CheckpointError(f"checkpoint {js_path}: config lacks expected keys {missing}")
    return state_dict, meta


def check_state_dict(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor]) -> None:
    """Raise :class:`CheckpointError` naming every missing/unexpected key and shape mismatch."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    mismatched = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state_dict))
        if tuple(own[k].shape) != tuple(state_dict[k].shape)
    ]
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected}")
        if mismatched:
            parts.append("shape mismatches [" + "; ".join(mismatched) + "]")
        raise CheckpointError(f"state_dict does not fit {type(model).__name__}: " + ", ".join(parts))
