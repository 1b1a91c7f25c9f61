"""safetensors checkpoints whose configuration travels in the file's metadata (no pickled code)."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_model, save_model
from torch import nn


def save_checkpoint(module: nn.Module, path: str | Path, *, kind: str, config: dict,
                    extra: dict[str, str] | None = None) -> Path:
    """Every tensor of ``module`` (shared tensors once) with ``kind`` and ``config`` (JSON) as metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(module, str(path), metadata={"kind": kind, "config": json.dumps(config), **(extra or {})})
    return path


def read_checkpoint_config(path: str | Path, *, kind: str) -> tuple[dict, dict[str, str]]:
    """``(config, metadata)`` of a checkpoint of ``kind``; a clear error for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except SafetensorError as error:
        raise ValueError(f"{path}: damaged safetensors file ({error})") from error
    if "kind" not in metadata:  # files written before the shared format (physiflow 0.1 development builds)
        legacy = metadata.get("tracker_config") if kind == "MotionTracker" else (
            metadata.get("config") if metadata.get("generator") == kind else None)
        if legacy is not None:
            return json_config(legacy, source=path), metadata
    if metadata.get("kind") != kind:
        raise ValueError(f"{path}: not a {kind} checkpoint (it holds {metadata.get('kind')!r})")
    return json_config(metadata["config"], source=path), metadata


def read_json(path: str | Path, *, what: str = "JSON file"):
    """The JSON in ``path``; a missing, unreadable or broken file raises a ``ValueError`` naming it and what is
    wrong (``what``: what the file is, for the message)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: {what} missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: {what} is not valid JSON ({error})") from error


def json_config(raw: str, *, source: str | Path):
    """JSON text held in a checkpoint's metadata; broken text raises a ``ValueError`` naming ``source``."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError as error:
        raise ValueError(f"{source}: its metadata is not valid JSON ({error})") from error


def load_weights(module: nn.Module, path: str | Path, *, device: str = "cpu") -> nn.Module:
    """Load ``path`` into ``module`` strictly; a mismatch names the missing and unexpected tensors, a damaged
    file (truncated, or with non-finite weights) raises a ``ValueError`` naming the file."""
    try:
        missing, unexpected = load_model(module, str(path), strict=False, device=str(device))
    except SafetensorError as error:
        raise ValueError(f"{path}: damaged safetensors file ({error})") from error
    if missing or unexpected:
        raise ValueError(f"{path}: checkpoint does not match the model (missing {missing}, extra {unexpected})")
    bad = [name for name, value in module.state_dict().items() if value.is_floating_point() and
           not torch.isfinite(value).all()]
    if bad:
        raise ValueError(f"{path}: non-finite values in {bad[:5]}{' ...' if len(bad) > 5 else ''}: the file is "
                         "damaged or came from a diverged run")
    return module


def _holds_tuple(hint) -> bool:
    """Whether a field of type ``hint`` holds a tuple (``tuple[...]``, or a union with one)."""
    if typing.get_origin(hint) is tuple or hint is tuple:
        return True
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_holds_tuple(arg) for arg in typing.get_args(hint))
    return False


def config_from_dict(config_class: type, raw: dict, *, source: str | Path = "checkpoint"):
    """``config_class(**raw)`` for a dataclass, with JSON lists turned back into tuples where the field's type
    says tuple; fields ``raw`` lacks keep their defaults, and an unknown field raises a ``ValueError`` naming
    ``source``."""
    hints = typing.get_type_hints(config_class)
    known = {f.name for f in dataclasses.fields(config_class)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"{source}: unknown {config_class.__name__} fields {unknown}")
    return config_class(**{k: tuple(v) if isinstance(v, list) and _holds_tuple(hints[k]) else v
                           for k, v in raw.items()})
