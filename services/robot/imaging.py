"""Camera image codecs: colour to JPEG, depth to zlib-compressed uint16 millimetres.

One place for both directions, used by the robot service (when a backend hands it raw pixels) and by the
MuJoCo render process (which encodes beside its renderer, so the control process never spends its GIL on it).
"""

from __future__ import annotations

import io
import zlib

import numpy as np

from tripilot.shared import messages as m


def encode_pixels(stream: str, pixels: np.ndarray, jpeg_quality: int) -> tuple[m.ImageEncoding, bytes]:
    """(encoding, bytes) of one image: ``color`` (H, W, 3) uint8 as JPEG, ``depth`` (H, W) uint16 mm as zlib."""
    if stream == "color":
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(pixels, dtype=np.uint8)).save(buf, format="JPEG", quality=jpeg_quality)
        return "jpeg", buf.getvalue()
    return "zlib-u16-mm", zlib.compress(np.ascontiguousarray(pixels, dtype="<u2").tobytes(), 1)


def decode_pixels(encoding: str, data: bytes, width: int, height: int) -> np.ndarray:
    """The inverse of :func:`encode_pixels`: (H, W, 3) uint8 or (H, W) uint16 mm."""
    if encoding == "jpeg":
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    raw = zlib.decompress(data)
    return np.frombuffer(raw, dtype="<u2").reshape(height, width)
