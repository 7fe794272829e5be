"""Image decoding: bit depths, channel order, alpha, masks, EXIF, corrupt files."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from priorbake.errors import InputError
from priorbake.scene.images import image_has_alpha, load_image, load_mask, read_image_size
from priorbake.scene.types import View


def _view(path: Path, size, *, mask_path=None, alpha_mask=False) -> View:
    return View(
        name=path.name,
        image_path=path,
        size=size,
        K=np.eye(3),
        cam_from_world=np.eye(3, 4),
        mask_path=mask_path,
        alpha_mask=alpha_mask,
    )


def _pattern(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_8bit_rgb_is_rgb_order_and_unit_range(tmp_path):
    rgb = _pattern(5, 7)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), rgb[:, :, ::-1])
    loaded = load_image(_view(path, (7, 5)))
    assert loaded.rgb.dtype == np.float32 and loaded.rgb.shape == (5, 7, 3)
    np.testing.assert_array_equal(loaded.rgb, rgb.astype(np.float32) / np.float32(255))
    assert loaded.mask is None and loaded.size == (7, 5)


def test_16bit_png_divides_by_65535(tmp_path):
    rgb16 = np.random.default_rng(1).integers(0, 65536, size=(4, 6, 3), dtype=np.uint16)
    rgb16[0, 0] = (65535, 0, 1)
    path = tmp_path / "b.png"
    cv2.imwrite(str(path), rgb16[:, :, ::-1])
    loaded = load_image(_view(path, (6, 4)))
    np.testing.assert_allclose(loaded.rgb, rgb16.astype(np.float64) / 65535.0, rtol=0, atol=1e-7)
    assert loaded.rgb[0, 0, 0] == 1.0 and loaded.rgb[0, 0, 1] == 0.0


def test_grey_becomes_rgb(tmp_path):
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    path = tmp_path / "g.png"
    cv2.imwrite(str(path), grey)
    loaded = load_image(_view(path, (4, 3)))
    for c in range(3):
        np.testing.assert_array_equal(loaded.rgb[:, :, c], grey / np.float32(255))


def test_rgba_composited_on_white_and_alpha_is_mask(tmp_path):
    rgb = _pattern(4, 4, seed=2)
    alpha = np.array(
        [[0, 64, 127, 128], [255, 255, 0, 200], [10, 250, 130, 126], [0, 0, 255, 255]],
        dtype=np.uint8,
    )
    path = tmp_path / "rgba.png"
    cv2.imwrite(str(path), np.dstack([rgb[:, :, ::-1], alpha]))
    loaded = load_image(_view(path, (4, 4), alpha_mask=True))
    a = alpha[..., None].astype(np.float64) / 255
    expected = rgb / 255.0 * a + (1 - a)
    np.testing.assert_allclose(loaded.rgb, expected, atol=1e-6)
    np.testing.assert_array_equal(loaded.mask, alpha > 127.5)
    np.testing.assert_array_equal(loaded.rgb[alpha == 0], 1.0)  # fully transparent = white
    # Without alpha_mask the image is still composited, but there is no mask.
    plain = load_image(_view(path, (4, 4)))
    np.testing.assert_allclose(plain.rgb, expected, atol=1e-6)
    assert plain.mask is None
    assert image_has_alpha(path)


def test_separate_mask_file_resized_with_nearest(tmp_path):
    path = tmp_path / "img.png"
    cv2.imwrite(str(path), _pattern(6, 8))
    small = np.zeros((3, 4), dtype=np.uint8)
    small[1, 2] = 255
    small[0, 0] = 1  # any non-zero value is object
    mask_path = tmp_path / "mask.png"
    cv2.imwrite(str(mask_path), small)
    loaded = load_image(_view(path, (8, 6), mask_path=mask_path))
    expected = np.kron(small > 0, np.ones((2, 2), dtype=bool))
    np.testing.assert_array_equal(loaded.mask, expected)
    # A colour mask: non-zero in any channel.
    colour = np.zeros((6, 8, 3), dtype=np.uint8)
    colour[2, 3, 1] = 9
    cv2.imwrite(str(mask_path), colour)
    assert load_mask(mask_path, (8, 6)).sum() == 1 and load_mask(mask_path, (8, 6))[2, 3]


def test_alpha_and_mask_file_intersect(tmp_path):
    path = tmp_path / "img.png"
    alpha = np.zeros((2, 2), dtype=np.uint8)
    alpha[0, :] = 255
    cv2.imwrite(str(path), np.dstack([_pattern(2, 2), alpha]))
    mask_path = tmp_path / "m.png"
    cv2.imwrite(str(mask_path), np.array([[255, 0], [255, 0]], dtype=np.uint8))
    loaded = load_image(_view(path, (2, 2), mask_path=mask_path, alpha_mask=True))
    np.testing.assert_array_equal(loaded.mask, [[True, False], [False, False]])


def test_size_differs_from_camera(tmp_path):
    path = tmp_path / "s.png"
    cv2.imwrite(str(path), _pattern(5, 7))
    with pytest.raises(InputError) as err:
        load_image(_view(path, (8, 5)))
    assert str(err.value) == (
        f"{path}: the image size 7x5 differs from the camera's 8x5; use the images the cameras were calibrated on"
    )


def _corrupt_message(path):
    return f"{path}: the image file is truncated or corrupt; re-extract or re-download it"


def test_truncated_png(tmp_path):
    path = tmp_path / "t.png"
    cv2.imwrite(str(path), _pattern(32, 32))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as err:
        load_image(_view(path, (32, 32)))
    assert str(err.value) == _corrupt_message(path)


def test_truncated_jpeg_is_caught_although_libjpeg_only_warns(tmp_path):
    path = tmp_path / "t.jpg"
    cv2.imwrite(str(path), _pattern(64, 64))
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])
    assert cv2.imread(str(path)) is not None  # libjpeg pads the missing part with grey
    with pytest.raises(InputError) as err:
        load_image(_view(path, (64, 64)))
    assert str(err.value) == _corrupt_message(path)


def test_garbage_and_empty_files(tmp_path):
    garbage = tmp_path / "x.png"
    garbage.write_bytes(np.random.default_rng(0).bytes(500))
    empty = tmp_path / "e.jpg"
    empty.write_bytes(b"")
    for path in (garbage, empty):
        with pytest.raises(InputError) as err:
            load_image(_view(path, (4, 4)))
        assert str(err.value) == _corrupt_message(path)


def test_corrupt_png_crc(tmp_path):
    path = tmp_path / "c.png"
    cv2.imwrite(str(path), _pattern(16, 16))
    data = bytearray(path.read_bytes())
    idat = data.find(b"IDAT")
    data[idat + 10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(InputError) as err:
        load_image(_view(path, (16, 16)))
    assert str(err.value) == _corrupt_message(path)


def test_missing_image_file(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(InputError) as err:
        load_image(_view(path, (4, 4)))
    assert str(err.value) == f"{path}: image file not found; check the scene's image folder"


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def test_exif_orientation_is_not_applied(tmp_path):
    """COLMAP calibrates on the stored pixels, so the stored (unrotated) size is the one that counts."""
    rgb = _pattern(20, 36)
    ok, encoded = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    path = tmp_path / "rot.jpg"
    path.write_bytes(_with_exif_orientation(encoded.tobytes(), 6))
    assert cv2.imread(str(path)).shape[:2] == (36, 20)  # OpenCV's default would rotate it
    assert read_image_size(path) == (36, 20)
    loaded = load_image(_view(path, (36, 20)))
    assert loaded.size == (36, 20)
    # The same stream without the EXIF block.
    same_pixels = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(loaded.rgb, same_pixels / np.float32(255))
    assert not image_has_alpha(path)


def test_read_image_size_formats(tmp_path):
    img = _pattern(13, 21)
    for ext in (".png", ".jpg", ".bmp", ".tif"):
        path = tmp_path / f"s{ext}"
        cv2.imwrite(str(path), img)
        assert read_image_size(path) == (21, 13), ext
    grey16 = tmp_path / "g16.png"
    cv2.imwrite(str(grey16), np.zeros((3, 5), dtype=np.uint16))
    assert read_image_size(grey16) == (5, 3)
    assert not image_has_alpha(grey16)
