"""Atomic file writes shared by every stage (a crash never leaves a half-written file)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def _atomic(path: Path, mode: str):
    """Yields a file in ``path``'s folder that replaces ``path`` only when the block ends
    without an exception (temp file + ``os.replace``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save_npz(path: str | os.PathLike, **arrays) -> Path:
    """Writes ``arrays`` to ``path`` (.npz) atomically."""
    path = Path(path)
    with _atomic(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` to ``path`` atomically."""
    path = Path(path)
    with _atomic(path, "w") as f:
        f.write(text)
    return path


def atomic_write_json(path: str | os.PathLike, obj) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_tagged_json(path, fmt: str, parse, error: type[Exception]):
    """Reads a JSON record whose ``format`` field must be ``fmt`` and parses it.

    Returns:
      (record, parse(record)).

    Raises:
      ``error``: unreadable file, another format, or a record ``parse`` rejects.
    """
    path = Path(path)
    try:
        info = json.loads(path.read_text())
    except Exception as exc:
        raise error(f"cannot read {path}: {exc}") from exc
    if not isinstance(info, dict) or info.get("format") != fmt:
        raise error(f"{path} is not a {fmt} record")
    try:
        return info, parse(info)
    except Exception as exc:
        raise error(f"cannot read {path}: {exc}") from exc


def digest(*trees) -> str:
    """A content hash of pytrees (arrays by dtype, shape and bytes; other leaves by their
    JSON), so a stored result can name exactly the model or policy it came from."""
    import jax

    h = hashlib.sha256()
    for tree in trees:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        h.update(str(treedef).encode())
        for leaf in leaves:
            if isinstance(leaf, (str, int, float, bool)) or leaf is None:
                h.update(json.dumps(leaf).encode())
            else:
                a = np.ascontiguousarray(np.asarray(leaf))
                h.update(f"{a.dtype}{a.shape}".encode())
                h.update(a.tobytes())
    return h.hexdigest()[:16]
