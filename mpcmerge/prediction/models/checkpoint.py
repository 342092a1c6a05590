"""Checkpoint files of the learned predictors: a content digest and a write in one piece.

``torch.load`` does not check the bytes of a tensor, so a flipped bit in the weights would load
silently; every checkpoint therefore carries ``sha256``, :func:`checkpoint_digest` of its other
fields (tensors by dtype, shape and bytes), checked on load.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mpcmerge.data.io import atomic_open

__all__ = ["CHECKSUM_KEY", "checkpoint_digest", "save_checkpoint"]

CHECKSUM_KEY = "sha256"
"""Field of a checkpoint holding :func:`checkpoint_digest` of the others."""


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}:".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, Mapping):
        h.update(f"D{len(value)}:".encode())
        for k in sorted(value, key=repr):
            _feed(h, k)
            _feed(h, value[k])
    elif isinstance(value, list | tuple):
        h.update(f"L{len(value)}:".encode())
        for v in value:
            _feed(h, v)
    else:
        h.update(f"V{value!r};".encode())


def checkpoint_digest(ckpt: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of a checkpoint's content: every field but ``sha256``, tensors by dtype, shape, bytes.

    Independent of the order of mappings and of how ``torch.save`` laid the file out.
    """
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in ckpt.items() if k != CHECKSUM_KEY})
    return h.hexdigest()


def save_checkpoint(ckpt: Mapping[str, Any], path: str | Path) -> Path:
    """Write a checkpoint dict with its digest (field ``sha256``) atomically; returns the path.

    The file is serialised in memory first and written in one piece (a failed write, e.g. a full
    disk, leaves no file: see :func:`~mpcmerge.data.io.atomic_open`).

    Raises
    ------
    OutputError
        If the file cannot be written (full disk, read-only folder).
    """
    path = Path(path)
    buf = io.BytesIO()
    torch.save({**ckpt, CHECKSUM_KEY: checkpoint_digest(ckpt)}, buf)
    with atomic_open(path, "wb") as fh:
        fh.write(buf.getbuffer())
    return path
