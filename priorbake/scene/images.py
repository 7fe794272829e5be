"""Image decoding: RGB(A), alpha compositing, masks.

Images are decoded with ``cv2.IMREAD_UNCHANGED``, which keeps the alpha
channel and 16-bit samples and does not apply EXIF orientation: the pixels
come out as stored, which is what COLMAP (and so the camera) saw. The decoded
size must equal the view's size; a mismatch is an error, never a silent
resize, because K would no longer describe the pixels.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import simplejpeg

from priorbake.errors import InputError
from priorbake.scene.types import View

__all__ = [
    "LoadedImage",
    "decode_image",
    "image_has_alpha",
    "load_image",
    "load_mask",
    "read_image_size",
]

_CVT_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# JPEG start-of-frame markers carry the size; C4 (DHT), C8 (JPG) and CC (DAC) are not frames.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass
class LoadedImage:
    """A decoded view image.

    Attributes:
        rgb: (H, W, 3) float32 RGB in [0, 1], alpha composited on white.
        mask: (H, W) bool, True on the object, or None when the view has no mask.
    """

    rgb: np.ndarray
    mask: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        return (self.rgb.shape[1], self.rgb.shape[0])


def _read_bytes(path: Path) -> bytes:
    return _read_head(path, -1)


def _looks_truncated(data: bytes) -> bool:
    """True when a PNG or JPEG stream visibly ends early.

    libjpeg decodes a truncated JPEG into a grey-padded image with only a
    warning, so decoding alone does not catch it: the entropy-coded data of the
    last scan must be followed by the EOI marker (0xFFD9 cannot occur inside
    scan data, whose 0xFF bytes are stuffed).
    """
    if data.startswith(_PNG_SIGNATURE):
        return _PNG_IEND not in data[-64:]
    if data.startswith(b"\xff\xd8"):
        last_scan = data.rfind(b"\xff\xda")
        return last_scan < 0 or data.find(b"\xff\xd9", last_scan) < 0
    return False


def _decode_jpeg_strict(data: bytes, path: Path) -> np.ndarray | None:
    """A JPEG decoded by libjpeg-turbo with its warnings as errors, or None for colour
    spaces it cannot convert (CMYK), which OpenCV decodes.

    libjpeg recovers from garbled scan data ("Corrupt JPEG data: ...") with only a
    warning and grey or smeared blocks; OpenCV prints the warning and returns the
    image. simplejpeg's strict mode raises it instead, on the same decoder, whose
    pixels equal OpenCV's (a test compares them).
    """
    try:
        header = simplejpeg.decode_jpeg_header(data)
    except ValueError as exc:
        raise InputError(
            f"{path}: the JPEG header is corrupt ({exc}); re-extract or re-download it"
        ) from None
    colorspace = header[2]
    if colorspace not in ("YCbCr", "RGB", "Gray"):
        return None
    try:
        if colorspace == "Gray":
            return simplejpeg.decode_jpeg(data, colorspace="GRAY", strict=True)[:, :, 0]
        return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
    except ValueError as exc:
        raise InputError(
            f"{path}: the JPEG data is corrupt (libjpeg: {exc}); re-extract or re-download it"
        ) from None


def decode_image(path: str | Path) -> np.ndarray:
    """Decode an image file as stored (no EXIF rotation), channels in RGB(A) order.

    Args:
        path: image file.
    Returns:
        (H, W) or (H, W, 3|4) array of the file's dtype (uint8, uint16 or float32).
    Raises:
        InputError: the file is missing, unreadable, truncated or corrupt.
    """
    path = Path(path)
    data = _read_bytes(path)
    if not data or _looks_truncated(data):
        raise InputError(
            f"{path}: the image file is truncated or corrupt; re-extract or re-download it"
        )
    if data.startswith(b"\xff\xd8"):
        rgb = _decode_jpeg_strict(data, path)
        if rgb is not None:
            return rgb
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise InputError(
            f"{path}: the image file is truncated or corrupt; re-extract or re-download it"
        )
    if image.ndim == 3:
        if image.shape[2] == 1:
            image = image[:, :, 0]
        elif image.shape[2] == 2:  # grey + alpha
            image = np.concatenate([image[:, :, :1]] * 3 + [image[:, :, 1:]], axis=2)
        elif image.shape[2] in (3, 4) and image.dtype in _CVT_DTYPES:
            # one vectorised pass instead of a reversed view and its copy
            code = cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGBA
            image = cv2.cvtColor(image, code)
        elif image.shape[2] == 3:
            image = image[:, :, ::-1]
        elif image.shape[2] == 4:
            image = image[:, :, [2, 1, 0, 3]]
        else:
            raise InputError(
                f"{path}: unsupported image with {image.shape[2]} channels; convert it to RGB or "
                "RGBA"
            )
    return np.ascontiguousarray(image)


def _to_unit_float(image: np.ndarray, path: Path) -> np.ndarray:
    # One pass, no float32 temporary: the same division as astype, then /.
    if image.dtype == np.uint8:
        return np.divide(image, np.float32(255.0), dtype=np.float32)
    if image.dtype == np.uint16:
        return np.divide(image, np.float32(65535.0), dtype=np.float32)
    if image.dtype in (np.float32, np.float64):
        return np.clip(np.nan_to_num(image.astype(np.float32), nan=0.0), 0.0, 1.0)
    raise InputError(
        f"{path}: unsupported image sample type {image.dtype}; convert it to 8- or 16-bit PNG or "
        "JPEG"
    )


def _check_size(found: tuple[int, int], expected: tuple[int, int], path: Path, what: str) -> None:
    if tuple(found) != tuple(expected):
        raise InputError(
            f"{path}: the {what} size {found[0]}x{found[1]} differs from the camera's "
            f"{expected[0]}x{expected[1]}; use the images the cameras were calibrated on"
        )


def load_mask(path: str | Path, size: tuple[int, int]) -> np.ndarray:
    """Read a mask image: non-zero (in any colour channel) = object.

    A mask whose size differs from ``size`` is resized with nearest-neighbour
    sampling (DTU masks are sometimes stored at another resolution).

    Args:
        path: mask image file.
        size: (w, h) of the view.
    Returns:
        (H, W) bool.
    """
    path = Path(path)
    raw = decode_image(path)
    if raw.ndim == 3:
        raw = raw[:, :, :3].max(axis=2)  # an alpha channel in a mask file carries no meaning here
    mask = raw > 0
    w, h = int(size[0]), int(size[1])
    if mask.shape != (h, w):
        mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return mask


def load_image(view: View) -> LoadedImage:
    """Decode a view's image to RGB in [0, 1] with its mask.

    An alpha channel is composited on white; when ``view.alpha_mask`` it also
    gives the mask (alpha > 0.5). A separate mask file (``view.mask_path``)
    gives the mask too; when a view has both, the mask is their intersection.

    Args:
        view: a :class:`priorbake.scene.types.View`.
    Returns:
        LoadedImage with rgb (H, W, 3) float32 and mask (H, W) bool or None.
    Raises:
        InputError: missing, truncated or corrupt file, or a size that is not the camera's.
    """
    path = Path(view.image_path)
    raw = decode_image(path)
    h, w = raw.shape[:2]
    _check_size((w, h), view.size, path, "image")
    pixels = _to_unit_float(raw, path)
    mask = None
    if pixels.ndim == 2:
        rgb = np.repeat(pixels[:, :, None], 3, axis=2)
    elif pixels.shape[2] == 4:
        alpha = pixels[:, :, 3:4]
        rgb = pixels[:, :, :3] * alpha + (np.float32(1.0) - alpha)
        if view.alpha_mask:
            mask = alpha[:, :, 0] > 0.5
    else:
        rgb = pixels
    if view.mask_path is not None:
        file_mask = load_mask(view.mask_path, view.size)
        mask = file_mask if mask is None else (mask & file_mask)
    elif view.alpha_mask and mask is None:
        mask = np.ones(
            (h, w), dtype=bool
        )  # alpha_mask promised but the file has no alpha: all object
    return LoadedImage(rgb=np.ascontiguousarray(rgb, dtype=np.float32), mask=mask)


def _png_header(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, colour type) from a PNG's IHDR chunk."""
    if len(data) >= 26 and data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return width, height, data[25]
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first start-of-frame segment of a JPEG."""
    if not data.startswith(b"\xff\xd8"):
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _JPEG_SOF:
            if pos + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return width, height
        if marker == 0xDA:  # start of scan before any frame header: malformed
            return None
        pos += 2 + length
    return None


def _read_head(path: Path, nbytes: int) -> bytes:
    """The first ``nbytes`` of an image file (all of it for -1), or one clear error."""
    try:
        with open(path, "rb") as f:
            return f.read(nbytes)
    except FileNotFoundError:
        raise InputError(f"{path}: image file not found; check the scene's image folder") from None
    except OSError as exc:
        raise InputError(
            f"{path}: cannot read the image ({exc.strerror}); check its permissions"
        ) from None


def read_image_size(path: str | Path) -> tuple[int, int]:
    """The stored (width, height) of an image, as :func:`load_image` decodes it.

    PNG and JPEG sizes come from the header (the first 64 KiB, without
    decoding); other formats are decoded.

    Args:
        path: image file.
    Returns:
        (w, h).
    Raises:
        InputError: missing or undecodable file.
    """
    path = Path(path)
    head = _read_head(path, 1 << 16)
    png = _png_header(head)
    if png is not None:
        return png[0], png[1]
    if head.startswith(b"\xff\xd8"):
        size = _jpeg_size(head)
        if size is None:  # frame header beyond 64 KiB (large EXIF blocks): read all of it
            size = _jpeg_size(_read_bytes(path))
        if size is not None:
            return size
    image = decode_image(path)
    return image.shape[1], image.shape[0]


def image_has_alpha(path: str | Path) -> bool:
    """True when the image file has an alpha channel (PNG colour types 4 and 6, or decoded RGBA).

    JPEG never has one; other formats are decoded to find out.
    """
    path = Path(path)
    head = _read_head(path, 64)
    png = _png_header(head)
    if png is not None:
        return png[2] in (4, 6)
    if head.startswith(b"\xff\xd8"):
        return False
    image = decode_image(path)
    return image.ndim == 3 and image.shape[2] == 4
