"""The confusion-matrix picture of `polyumi train-classifier`, drawn with cv2 (no matplotlib in the stack).

Rows are the true classes, columns the predicted ones. Each cell shows its count and its share of the row; the
shading is row-normalized (white = 0 %, dark blue = 100 % of that class's predictions), so classes with
different sample counts read alike. Diagonal cells (correct predictions) are outlined in green, as in the
paper's figures. The layout is fixed (``confusion_image_size``), so the PNG's size depends only on the
number of classes; names longer than their space are shortened with "..".
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from polyumi.learning.errors import LearningError

logger = logging.getLogger(__name__)

CELL = 80  # px per confusion cell
LABEL_W = 150  # px for the row (true class) names
AXIS_W = 26  # px for the vertical "true" caption
TITLE_H = 34  # px for the title line
AXIS_H = 22  # px for the "predicted" caption
NAMES_H = 24  # px for the column (predicted class) names
MARGIN = 14  # px right and below the grid
FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
DARK = (120, 45, 10)  # BGR of a full row (100 %): dark blue
GREEN = (40, 170, 40)
GRID = (200, 200, 200)


def confusion_image_size(n_classes: int) -> tuple[int, int]:
    """(height, width) in pixels of the rendered matrix for ``n_classes`` classes."""
    grid = n_classes * CELL
    return TITLE_H + AXIS_H + NAMES_H + grid + MARGIN, AXIS_W + LABEL_W + max(grid, 4 * CELL) + MARGIN


def _fit(text: str, max_w: int, scale: float, thickness: int = 1) -> str:
    """The longest prefix of text (with '..' when cut) whose rendered width is at most max_w."""
    if cv2.getTextSize(text, FONT, scale, thickness)[0][0] <= max_w:
        return text
    for n in range(len(text) - 1, 0, -1):
        cut = text[:n] + ".."
        if cv2.getTextSize(cut, FONT, scale, thickness)[0][0] <= max_w:
            return cut
    return ""


def _put_centered(img: npt.NDArray[np.uint8], text: str, cx: int, cy: int, scale: float, color: tuple[int, int, int],
                  thickness: int = 1) -> None:
    (w, h), _ = cv2.getTextSize(text, FONT, scale, thickness)
    cv2.putText(img, text, (cx - w // 2, cy + h // 2), FONT, scale, color, thickness, cv2.LINE_AA)


def render_confusion(counts: npt.ArrayLike, classes: Sequence[str], title: str = "") -> npt.NDArray[np.uint8]:
    """A (H, W, 3) uint8 BGR image (ready for cv2.imwrite) of a confusion matrix counts[true, predicted]."""
    c = np.asarray(counts, dtype=np.int64)
    n = len(classes)
    if c.shape != (n, n):
        raise LearningError(f"confusion counts: expected ({n}, {n}) for {n} classes, got {c.shape}")
    h, w = confusion_image_size(n)
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    x0 = AXIS_W + LABEL_W
    y0 = TITLE_H + AXIS_H + NAMES_H
    rows = c.sum(axis=1)
    frac = np.divide(c, np.maximum(rows, 1)[:, None], dtype=np.float64)

    if title:
        cv2.putText(img, _fit(title, w - 2 * 8, 0.55), (8, 23), FONT, 0.55, BLACK, 1, cv2.LINE_AA)
    _put_centered(img, "predicted", x0 + n * CELL // 2, TITLE_H + AXIS_H // 2, 0.5, BLACK)
    # The vertical "true" caption: drawn horizontally on a strip, then rotated.
    strip = np.full((AXIS_W, n * CELL, 3), 255, dtype=np.uint8)
    _put_centered(strip, "true", n * CELL // 2, AXIS_W // 2, 0.5, BLACK)
    img[y0 : y0 + n * CELL, 0:AXIS_W] = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)

    name_scale = 0.45
    for j, name in enumerate(classes):
        _put_centered(img, _fit(name, CELL - 6, name_scale), x0 + j * CELL + CELL // 2, TITLE_H + AXIS_H + NAMES_H // 2,
                      name_scale, BLACK)
    for i, name in enumerate(classes):
        label = _fit(name, LABEL_W - 10, 0.5)
        tw, th = cv2.getTextSize(label, FONT, 0.5, 1)[0]
        cv2.putText(img, label, (x0 - 8 - tw, y0 + i * CELL + CELL // 2 + th // 2), FONT, 0.5, BLACK, 1, cv2.LINE_AA)

    for i in range(n):
        for j in range(n):
            p = float(frac[i, j])
            color = tuple(round(255 + (d - 255) * p) for d in DARK)
            ya, xa = y0 + i * CELL, x0 + j * CELL
            cv2.rectangle(img, (xa, ya), (xa + CELL - 1, ya + CELL - 1), color, thickness=-1)
            ink = WHITE if p > 0.5 else BLACK
            _put_centered(img, str(int(c[i, j])), xa + CELL // 2, ya + CELL // 2 - 10, 0.65, ink, 2)
            _put_centered(img, f"{100 * p:.0f}%", xa + CELL // 2, ya + CELL // 2 + 16, 0.45, ink)
    for k in range(n + 1):
        cv2.line(img, (x0, y0 + k * CELL), (x0 + n * CELL, y0 + k * CELL), GRID, 1)
        cv2.line(img, (x0 + k * CELL, y0), (x0 + k * CELL, y0 + n * CELL), GRID, 1)
    for i in range(n):
        ya, xa = y0 + i * CELL, x0 + i * CELL
        cv2.rectangle(img, (xa + 1, ya + 1), (xa + CELL - 2, ya + CELL - 2), GREEN, 2)
    return img


def confusion_png(counts: npt.ArrayLike, classes: Sequence[str], title: str = "") -> bytes:
    """The rendered matrix, PNG-encoded (the caller writes it, atomically)."""
    ok, buf = cv2.imencode(".png", render_confusion(counts, classes, title))
    if not ok:
        raise LearningError("cv2 could not encode the confusion matrix PNG")
    return bytes(buf.tobytes())


def write_confusion_png(path: str, counts: npt.ArrayLike, classes: Sequence[str], title: str = "") -> None:
    """Render and write the PNG (not atomically; train_classifier uses confusion_png); OSError when it cannot."""
    if not cv2.imwrite(path, render_confusion(counts, classes, title)):
        raise OSError(f"{path}: cv2 could not write the confusion matrix PNG")
