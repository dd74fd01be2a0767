"""Minimal PNG writer (no imaging dependency) for previews of episodes."""

import struct
import zlib

import numpy as np


def write_png(path: str, rgb: np.ndarray) -> None:
    """Writes an [H, W, 3] u8 image."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
        f.write(chunk(b"IDAT", zlib.compress(raw, 6)))
        f.write(chunk(b"IEND", b""))


def contact_sheet(rgb: np.ndarray) -> np.ndarray:
    """[T, C, H, W, 3] -> one image: cameras as rows, steps as columns."""
    t, c, h, w, _ = rgb.shape
    return rgb.transpose(1, 2, 0, 3, 4).reshape(c * h, t * w, 3)
