"""An image file's size from its header: JPEG's SOF marker without decoding, else OpenCV."""

from __future__ import annotations

import os
import struct

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(path) -> tuple[int, int] | None:
    """(height, width) from a JPEG's SOF header without decoding, or None if not parseable."""
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"\xff\xd8":
                return None
            while True:
                b = f.read(1)
                if not b:
                    return None
                if b != b"\xff":
                    continue
                m = f.read(1)
                while m == b"\xff":
                    m = f.read(1)
                if not m:
                    return None
                marker = m[0]
                if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
                    continue
                if marker == 0xD9:
                    return None
                seg = f.read(2)
                if len(seg) < 2:
                    return None
                length = struct.unpack(">H", seg)[0]
                if marker in _SOF:
                    data = f.read(5)
                    if len(data) < 5:
                        return None
                    h, w = struct.unpack(">HH", data[1:5])
                    return (h, w) if h > 0 and w > 0 else None
                f.seek(length - 2, os.SEEK_CUR)
    except OSError:
        return None


def image_size(path) -> tuple[int, int] | None:
    """(height, width) of an image file (JPEG header, else an OpenCV decode), or None."""
    hw = jpeg_size(path)
    if hw is not None:
        return hw
    import cv2

    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[0]), int(img.shape[1])
