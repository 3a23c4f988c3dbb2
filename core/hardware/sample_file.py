"""The user's own sample: an image file (PNG, PGM or TIFF) checked before it becomes a die texture.

Both edges that take a user's file, ``hvslab trial --sample`` and the lab's upload, go through
:func:`sample_image`: the type is told by the content (the file's signature, then OpenCV must
decode it), the pixel size is read from the header before anything is decoded (a small file can
hold a huge image) and the byte size is bounded. Every refusal is one ValueError line.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from core.hardware.sample import Die, DieSpec, die_from_grey, grey_image, procedural_die

__all__ = ["MAX_SAMPLE_BYTES", "MAX_SAMPLE_PX", "sample_image", "read_sample_image", "sample_die"]

MAX_SAMPLE_BYTES = 64 * 1024 * 1024
"""Largest sample file accepted (an uncompressed 8k x 8k grey TIFF is 64 MiB)."""
MAX_SAMPLE_PX = 8192
"""Largest width and height of a sample image, pixels."""
_SIGNATURES = {
    b"\x89PNG\r\n\x1a\n": "PNG",
    b"P2": "PGM",
    b"P5": "PGM",
    b"II*\x00": "TIFF",
    b"MM\x00*": "TIFF",
}


def _image_type(content: bytes) -> str | None:
    return next((kind for sig, kind in _SIGNATURES.items() if content.startswith(sig)), None)


def _header_size(content: bytes, name: str) -> tuple[int, int]:
    """(width, height) from the image's header, without decoding its pixels."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(content)) as im:
                return im.size
    except Exception:  # PIL raises many kinds on a damaged header
        raise ValueError(f"{name}: not a readable image (damaged header)") from None


def sample_image(content: bytes, name: str) -> NDArray:
    """The grey image in a sample file's bytes; ValueError (one line) for anything but a PNG, PGM
    or TIFF of at most MAX_SAMPLE_PX x MAX_SAMPLE_PX pixels and MAX_SAMPLE_BYTES bytes."""
    if len(content) > MAX_SAMPLE_BYTES:
        raise ValueError(f"{name} is {len(content)} bytes; a sample image has at most {MAX_SAMPLE_BYTES}")
    kind = _image_type(content)
    if kind is None:
        raise ValueError(f"{name} is not a PNG, PGM or TIFF image")
    width, height = _header_size(content, name)
    if width > MAX_SAMPLE_PX or height > MAX_SAMPLE_PX:
        raise ValueError(f"{name} is {width}x{height} px; a sample image has at most {MAX_SAMPLE_PX}x{MAX_SAMPLE_PX}")
    img = cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{name}: not a readable {kind} image")
    return grey_image(img, name)


def read_sample_image(path: str | Path) -> NDArray:
    """:func:`sample_image` of a file, its size checked before it is read."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if not p.is_file():
            raise ValueError(f"{p}: not a file")
        if size > MAX_SAMPLE_BYTES:
            raise ValueError(f"{p} is {size} bytes; a sample image has at most {MAX_SAMPLE_BYTES}")
        content = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read it ({exc.strerror or exc})") from None
    return sample_image(content, str(p))


def sample_die(size_m: tuple[float, float], image: NDArray | None = None, seed: int = 0) -> Die:
    """The die of ``size_m`` (width, height, metres): textured with ``image`` (grey, from
    :func:`sample_image`) or the procedural texture of ``seed``. ValueError for a bad size."""
    spec = DieSpec(width_m=float(size_m[0]), height_m=float(size_m[1]), seed=int(seed))
    return procedural_die(spec) if image is None else die_from_grey(image, spec)
