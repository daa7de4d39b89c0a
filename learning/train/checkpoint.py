"""Checkpoint files: atomic writes, a versioned layout, and RNG state that survives `weights_only` loading.

A checkpoint is one `torch.save`d dict (see `docs/training.md`): format and version, the step, the
resolved training config, the model config, the normalization statistics, the model and EMA weights,
the optimizer and scheduler state and every rank's RNG state. Only tensors and plain Python values are
stored, so `torch.load(weights_only=True)` reads it: loading a checkpoint never runs pickled code.

Files are written to a temporary name in the same folder, fsynced, renamed over the target and the
folder fsynced: a crash leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import io
import logging
import os
import random
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from polyumi.learning.errors import CheckpointError

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "polyumi-checkpoint"
CHECKPOINT_VERSION = 1
LATEST = "latest.pt"
_STEP_RE = re.compile(r"^step_(\d{7,})\.pt$")


def checkpoint_name(step: int) -> str:
    """`step_0001234.pt`: sorts by step as text."""
    return f"step_{step:07d}.pt"


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable (no-op where directories cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same folder, fsync, rename, fsync the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def checkpoint_bytes(state: dict[str, Any]) -> bytes:
    """Serialize a checkpoint dict (adds format and version)."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, buf)
    return buf.getvalue()


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomically write one checkpoint file."""
    atomic_write_bytes(path, checkpoint_bytes(state))


def load_checkpoint(path: Path | str, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint written by `save_checkpoint`; CheckpointError says what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated file, not a torch file, unexpected pickled classes
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a polyumi checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    version = state.get("version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {version}, this code reads version {CHECKPOINT_VERSION}")
    return state


def step_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """(step, path) of every `step_XXXXXXX.pt` in `folder`, oldest first."""
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _STEP_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def prune_checkpoints(folder: Path, keep: int) -> list[Path]:
    """Delete all but the newest `keep` step checkpoints (keep <= 0 keeps all); returns what was deleted."""
    if keep <= 0:
        return []
    old = [p for _, p in step_checkpoints(folder)[:-keep]]
    for p in old:
        p.unlink(missing_ok=True)
        logger.debug("deleted old checkpoint %s", p)
    return old


# RNG state, as plain values (numpy's state holds an ndarray, which weights_only loading refuses).

def capture_rng() -> dict[str, Any]:
    """This process's python, numpy, torch (and CUDA, when initialized) RNG states."""
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": [str(name), torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss),
                  float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Undo `capture_rng` (CUDA states only when the same number of devices is present)."""
    random.setstate(_tuples(state["python"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"].cpu())
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


def _tuples(x: Any) -> Any:
    """random.setstate needs tuples; a round trip through some loaders may give lists."""
    if isinstance(x, list | tuple):
        return tuple(_tuples(v) for v in x)
    return x


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all CUDA devices too)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
