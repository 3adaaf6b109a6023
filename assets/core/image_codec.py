"""Compressed camera frames (JPEG, PNG) to HWC uint8 RGB arrays."""

from __future__ import annotations

import io

import numpy as np


def decode_rgb(data: bytes) -> np.ndarray:
    """Decode JPEG or PNG bytes to an (H, W, 3) uint8 RGB array.

    OpenCV decodes about twice as fast as PIL; when it refuses the bytes, PIL decodes them or
    raises an ``OSError``/``UnidentifiedImageError`` that says what is wrong (truncated, not an
    image, ...).
    """
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is not None:
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))
