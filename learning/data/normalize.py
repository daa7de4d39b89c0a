"""Input/output normalization: state and action min/max → [-1, 1] per dimension, audio mean/std per channel.

Computed once over the TRAINING episodes (``polyumi.learning.data.dataset.compute_normalizer``), saved as JSON
beside every checkpoint, and applied identically at deployment. Dimensions whose range is below ``MIN_RANGE``
(a constant width, an unused axis) map to 0 and unnormalize to their constant instead of dividing by ~0.

The rot6d dimensions of state and action are NOT range-normalized (as UMI): they are unit-vector entries already
in [-1, 1], and min/max over a hand-held trajectory would stretch second-order terms (R_rel[0,0] spans
[0.993, 1]: a gain of ~290) to the same loss weight as the motion. ``fit(..., fixed=...)`` records them as
(min, max) = (-1, 1), which makes normalize/unnormalize the identity on them in the same JSON format.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar, overload

import numpy as np
import numpy.typing as npt
import torch

from polyumi.learning.errors import DatasetError

logger = logging.getLogger(__name__)

MIN_RANGE = 1e-6
MIN_STD = 1e-3
NORMALIZER_VERSION = 1
MINMAX_KEYS = ("state", "action")
STD_KEYS = ("audio",)

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


@dataclass
class Normalizer:
    """Per-key statistics: ``minmax[key] = (min, max)`` vectors over the last axis; ``meanstd[key]`` per channel.

    ``normalize("state", x)`` works on numpy arrays or torch tensors (any leading dims; the last axis is the
    feature dimension; for audio the channel axis is -3, as in (..., 3, 128, 48)).
    """

    minmax: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)
    meanstd: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for kind, table in (("minmax", self.minmax), ("meanstd", self.meanstd)):
            for key, (a, b) in table.items():
                if len(a) != len(b) or not a:
                    raise DatasetError(
                        f"normalizer.{kind}[{key}]: expected two equal non-empty vectors, got {len(a)}, {len(b)}"
                    )
                if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
                    raise DatasetError(f"normalizer.{kind}[{key}]: expected finite statistics")

    @classmethod
    def fit(
        cls,
        minmax: dict[str, np.ndarray],
        meanstd: dict[str, np.ndarray],
        fixed: Mapping[str, Sequence[int]] | None = None,
    ) -> Normalizer:
        """From sample matrices: ``minmax[key]`` (N, D) and ``meanstd[key]`` (N, C, ...) (channel axis 1).

        ``fixed[key]`` lists dimensions of a min/max key that keep the fixed range [-1, 1] (identity), whatever
        the data: the rot6d components (features.STATE_ROT6D_DIMS, ACTION_ROT6D_DIMS).
        """
        mm: dict[str, tuple[list[float], list[float]]] = {}
        for key, x in minmax.items():
            xa = np.asarray(x, dtype=np.float64).reshape(-1, np.asarray(x).shape[-1])
            if xa.shape[0] == 0:
                raise DatasetError(f"normalizer: no samples for {key!r}")
            lo, hi = xa.min(axis=0), xa.max(axis=0)
            dims = list((fixed or {}).get(key, ()))
            if dims and (min(dims) < 0 or max(dims) >= xa.shape[1]):
                raise DatasetError(f"normalizer: fixed dims of {key!r} expected in [0, {xa.shape[1]}), got {dims}")
            lo[dims], hi[dims] = -1.0, 1.0
            mm[key] = (lo.tolist(), hi.tolist())
        ms: dict[str, tuple[list[float], list[float]]] = {}
        for key, x in meanstd.items():
            xa = np.asarray(x, dtype=np.float64)
            if xa.ndim < 2 or xa.shape[0] == 0:
                raise DatasetError(f"normalizer: expected (N, C, ...) samples for {key!r}, got {xa.shape}")
            flat = np.moveaxis(xa, 1, 0).reshape(xa.shape[1], -1)
            ms[key] = (flat.mean(axis=1).tolist(), flat.std(axis=1).tolist())
        return cls(minmax=mm, meanstd=ms)

    def _params(self, key: str) -> tuple[str, np.ndarray, np.ndarray]:
        if key in self.minmax:
            lo, hi = (np.asarray(v, dtype=np.float64) for v in self.minmax[key])
            return "minmax", lo, hi
        if key in self.meanstd:
            mean, std = (np.asarray(v, dtype=np.float64) for v in self.meanstd[key])
            return "meanstd", mean, std
        raise DatasetError(f"normalizer: no statistics for {key!r} (have {sorted([*self.minmax, *self.meanstd])})")

    @overload
    def normalize(self, key: str, x: np.ndarray) -> np.ndarray: ...
    @overload
    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor: ...
    def normalize(self, key: str, x: ArrayT) -> ArrayT:
        """To the model's scale: [-1, 1] for min/max keys, zero mean / unit std per channel for audio."""
        return self._apply(key, x, inverse=False)

    @overload
    def unnormalize(self, key: str, x: np.ndarray) -> np.ndarray: ...
    @overload
    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor: ...
    def unnormalize(self, key: str, x: ArrayT) -> ArrayT:
        """Back to physical units (the inverse of normalize; degenerate dims return their constant)."""
        return self._apply(key, x, inverse=True)

    def _apply(self, key: str, x: ArrayT, *, inverse: bool) -> ArrayT:
        kind, a, b = self._params(key)
        if kind == "minmax":
            rng = b - a
            ok = rng >= MIN_RANGE
            scale = np.where(ok, 2.0 / np.where(ok, rng, 1.0), 0.0)  # x -> (x - lo) * scale - 1 (or 0)
            offset = np.where(ok, -1.0, 0.0)
            inv_scale = np.where(ok, rng / 2.0, 0.0)
            inv_offset = np.where(ok, a + rng / 2.0, a)
            shape: tuple[int, ...] = (a.shape[0],)
            if x.shape[-1] != a.shape[0]:
                raise DatasetError(f"normalize {key!r}: expected last dimension {a.shape[0]}, got {tuple(x.shape)}")
            if inverse:
                return _affine(x, inv_scale, inv_offset, shape)
            return _affine(x, scale, offset - a * scale, shape)
        std = np.maximum(b, MIN_STD)
        if x.ndim < 3 or x.shape[-3] != a.shape[0]:
            raise DatasetError(f"normalize {key!r}: expected (..., {a.shape[0]}, F, T), got {tuple(x.shape)}")
        shape = (a.shape[0], 1, 1)
        if inverse:
            return _affine(x, std, a, shape)
        return _affine(x, 1.0 / std, -a / std, shape)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (saved as stats.json in run folders and as the attrs of the store's ``stats/<key>``)."""
        return {
            "version": NORMALIZER_VERSION,
            "minmax": {k: {"min": v[0], "max": v[1]} for k, v in self.minmax.items()},
            "meanstd": {k: {"mean": v[0], "std": v[1]} for k, v in self.meanstd.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        """The inverse of to_dict; DatasetError on another version or a malformed dict."""
        if not isinstance(d, dict) or d.get("version") != NORMALIZER_VERSION:
            got = d.get("version") if isinstance(d, dict) else type(d).__name__
            raise DatasetError(f"normalizer: expected version {NORMALIZER_VERSION}, got {got!r}")
        try:
            mm = {k: ([float(x) for x in v["min"]], [float(x) for x in v["max"]]) for k, v in d["minmax"].items()}
            ms = {k: ([float(x) for x in v["mean"]], [float(x) for x in v["std"]]) for k, v in d["meanstd"].items()}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DatasetError(f"normalizer: malformed statistics: {exc}") from exc
        return cls(minmax=mm, meanstd=ms)


def _affine(
    x: ArrayT, scale: npt.NDArray[np.float64], offset: npt.NDArray[np.float64], shape: tuple[int, ...]
) -> ArrayT:
    if isinstance(x, torch.Tensor):
        dtype = x.dtype if x.is_floating_point() else torch.float32
        s = torch.as_tensor(scale.reshape(shape), dtype=dtype, device=x.device)
        o = torch.as_tensor(offset.reshape(shape), dtype=dtype, device=x.device)
        return x.to(dtype) * s + o
    xa = np.asarray(x)
    dt = xa.dtype if np.issubdtype(xa.dtype, np.floating) else np.float32
    return (xa.astype(np.float64) * scale.reshape(shape) + offset.reshape(shape)).astype(dt)
