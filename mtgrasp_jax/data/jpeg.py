"""Image files: a JPEG's size from its header, its structure walked to the end, a full decode.

* :func:`jpeg_size`: ``(height, width)`` from the SOF header, without decoding;
* :func:`jpeg_problem`: what is wrong with a JPEG's structure (a truncated file, a missing
  end-of-image marker, a segment running past the end), walking every marker segment and
  every entropy-coded scan without decoding (fast: ``bytes.find``);
* :func:`image_problem`: the reader's check of one image file: its size (header, else an
  OpenCV decode), a size no camera image of a dataset has (a side over ``MAX_SIDE``), and the
  structure; with ``decode=True`` (``vmrd check``) also a full decode that must give the
  header's size without a single libjpeg warning (libjpeg fills the rows it could not decode
  with grey and only prints "Premature end of JPEG file" or "Corrupt JPEG data" on stderr);
* :func:`decode_rgb`: the (H, W, 3) uint8 RGB of a file, ``ValueError`` naming it if it does not
  decode (a truncated JPEG included: ``cv2.imdecode`` gives up where ``cv2.imread`` paints grey
  rows).
"""

from __future__ import annotations

import contextlib
import os
import struct
import sys
import tempfile

import numpy as np

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_SOS, _EOI = 0xDA, 0xD9
MAX_SIDE = 8192   # pixels; VMRD's images are about 1008 x 756, a JPEG header allows 65535


def _standalone(marker: int) -> bool:
    return marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7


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
                if _standalone(marker):
                    continue
                if marker == _EOI:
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


def is_jpeg(data: bytes) -> bool:
    return data[:2] == b"\xff\xd8"


def jpeg_problem(data: bytes) -> str | None:
    """What is wrong with the structure of the JPEG ``data`` (one phrase), or None when every
    segment and scan is complete up to the end-of-image marker (bytes after it are ignored)."""
    n, pos = len(data), 2
    seen_sof = seen_sos = False
    while True:
        pos = data.find(b"\xff", pos)   # libjpeg skips stray bytes between segments too
        while 0 <= pos < n - 1 and data[pos + 1] == 0xFF:
            pos += 1                    # fill bytes
        if pos < 0 or pos >= n - 1:
            return f"truncated: no end-of-image marker in its {n} bytes"
        marker = data[pos + 1]
        if marker == _EOI:
            if not (seen_sof and seen_sos):
                return "no image data before the end-of-image marker"
            return None
        if _standalone(marker) or marker == 0x00:
            pos += 2
            continue
        if pos + 4 > n:
            return f"truncated inside a marker at byte {pos}"
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        end = pos + 2 + length
        if length < 2 or end > n:
            return f"truncated: segment 0x{marker:02X} at byte {pos} runs past the end"
        seen_sof |= marker in _SOF
        if marker != _SOS:
            pos = end
            continue
        seen_sos = True
        pos = end
        while True:     # the entropy-coded data: FF is followed by 00 (stuffing) or RSTn
            pos = data.find(b"\xff", pos)
            if pos < 0 or pos >= n - 1:
                return f"truncated inside the image data ({n} bytes, no end-of-image marker)"
            nxt = data[pos + 1]
            if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                pos += 2
            elif nxt == 0xFF:
                pos += 1
            else:
                break


@contextlib.contextmanager
def _stderr_lines():
    """Collect what C code (libjpeg) writes to file descriptor 2 meanwhile (a list of lines,
    filled on exit). Redirects the process's stderr: for single-threaded checks only."""
    lines: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield lines
            finally:
                os.dup2(saved, 2)
                tmp.seek(0)
                text = tmp.read().decode("utf-8", "replace")
                lines.extend(ln.strip() for ln in text.splitlines() if ln.strip())
    finally:
        os.close(saved)


def _imdecode(data: bytes):
    import cv2

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def decode_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; ``ValueError`` naming the file if it does not
    decode (missing, not an image, or truncated)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ValueError(f"{path}: unreadable image ({e.strerror})") from None
    bgr = _imdecode(data) if data else None
    if bgr is None:
        raise ValueError(f"{path}: unreadable image")
    return bgr[:, :, ::-1].copy()


def image_problem(path, decode: bool = False) -> tuple[tuple[int, int] | None, str | None]:
    """``((height, width), None)`` for a good image file, else ``(size or None, problem)``: the
    problem starts with ``path``. The size comes from the JPEG header, else from an OpenCV
    decode (a PNG named .jpg); ``decode``: also decode a JPEG completely and verify it."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        return None, f"{path}: unreadable image ({e.strerror})"
    if not is_jpeg(data):
        img = _imdecode(data) if data else None
        if img is None:
            return None, f"{path}: unreadable image"
        hw = (int(img.shape[0]), int(img.shape[1]))
    else:
        hw = jpeg_size(path)
        if hw is None:
            return None, f"{path}: unreadable image (no JPEG size header)"
    if max(hw) > MAX_SIDE:
        return hw, (f"{path}: impossible image size {hw[0]} x {hw[1]} (height x width) in its "
                    f"header: more than {MAX_SIDE} pixels a side")
    if not is_jpeg(data):
        return hw, None
    problem = jpeg_problem(data)
    if problem is not None:
        return hw, f"{path}: corrupt JPEG, {problem}"
    if decode:
        with _stderr_lines() as messages:
            img = _imdecode(data)
        if img is None:
            return hw, f"{path}: corrupt JPEG, does not decode"
        if messages:
            return hw, f"{path}: corrupt JPEG, does not decode completely ({messages[0]})"
        if tuple(img.shape[:2]) != hw:
            return hw, (f"{path}: decodes to {img.shape[0]} x {img.shape[1]} pixels, its header "
                        f"says {hw[0]} x {hw[1]}")
    return hw, None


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
