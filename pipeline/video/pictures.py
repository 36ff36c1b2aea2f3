"""What decoding one image message gives: a :class:`Decoded` picture or a :class:`Failure`.

``index`` is the message's position on the image topic in file order (TIMELINE.frame_index);
``stamp_ns`` its header stamp (the log layer's stamp rule). Planes are uint8 views, full
resolution: ``yuv420`` -> (Y, U, V); ``bgr`` / ``rgb`` / ``gray`` -> (image,).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Decoded:
    """Pixels of one message. ``planes``: yuv420 -> (Y, U, V); bgr / rgb / gray -> (image,)."""

    index: int
    stamp_ns: int
    layout: str  # yuv420 | bgr | rgb | gray
    size: tuple[int, int]  # (w, h) of the full-resolution image
    planes: tuple[np.ndarray, ...]
    bgr_matrix: np.ndarray | None = None  # yuv420: (3, 4) colour transform for cv2.transform
    full_range: bool = False  # yuv420: full-range (JPEG) levels


@dataclass(frozen=True)
class Failure:
    """A message that gives no usable image; ``cause`` says why (shared by the frames of one span)."""

    index: int
    stamp_ns: int | None  # None where the message was never read
    reason: str  # a schemas.tables.QUARANTINE_REASONS code
    cause: str
