"""CMGS's loading path for its priors, step by step, re-implemented with torch.

Followed from Zero-4869/ConfidenceMattersGS at 06ed4249 (torchvision cannot be
installed beside this torch, so its Resize is reproduced below):

- ``scene/dataset_readers.py`` ``readColmapSceneInfo`` / ``readColmapCameras``
  (lines 85-126 and 152-166; image_name at 117, the sort at 166): cameras from ``sparse/0``, ``image_path =
  images/<basename>``, ``image_name = basename.split(".")[0]``, width and height
  from the camera, cameras sorted by image_name.
- ``readNerfSyntheticInfo`` / ``readCamerasFromTransforms`` (lines 214-267; cam_name at 223, image_name at 236):
  train *and* test frames, ``cam_name = path/file_path + ".png"``,
  ``image_name = Path(cam_name).stem``, size from the image.
- ``utils/camera_utils.py`` ``loadCam`` (lines 19-39): ``-r 1/2/4/8`` gives
  ``round(w / r), round(h / r)``; ``-r -1`` (the default) downscales images
  wider than 1600 px to 1600 with ``int(w / scale), int(h / scale)``.
- ``scene/cameras.py`` ``Camera.__init__`` (lines 120-149): ``folder_name`` is
  the folder above the image's, ``mode`` the image folder's name; COLMAP
  looks for ``depth_vggt/<name>_depth.pt`` and ``conf_vggt/<name>_conf.pt``,
  Blender for ``vggt/<mode>/depth|conf/<name>_depth|_conf.pt``. Without the
  folder ``depth_vggt_path`` is never set (AttributeError).
- ``scene/cameras.py`` ``process_image`` (lines 34-80): the image through
  ``PILtoTorch`` at the resolution (alpha, when the file has one, is the mask,
  thresholded at 0.5); ``resize = torchvision.transforms.Resize((H, W),
  BILINEAR)`` (line 55); ``depth_vggt = resize(torch.load(path))`` then
  ``[None]`` if 2-D (lines 67-71), zeroed outside the mask; confidence
  ``.float()``, resized, min-max normalised, zeroed outside the mask (72-77).
- ``train.py`` ``align_depth`` (lines 91-103) and the VGGT block of
  ``training``: the fit runs over ``loaded_mask > 0.5`` (all ones without alpha).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


class CMGSLoadError(Exception):
    """CMGS would have stopped here (the exception it would raise, by name)."""


def tv_resize(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``torchvision.transforms.Resize(size, BILINEAR)`` on a tensor (torchvision >= 0.17).

    ``functional.resize`` returns the input untouched when it already has the
    size; otherwise ``_functional_tensor.resize`` adds one leading axis when the
    input has fewer than 4 (``_cast_squeeze_in``) and calls
    ``interpolate(mode="bilinear", align_corners=False, antialias=True)``. A 2-D
    map becomes 3-D there, and interpolate refuses a 2-element size for it.
    """
    if list(img.shape[-2:]) == list(size):
        return img
    squeeze = img.ndim < 4
    x = img.unsqueeze(0) if squeeze else img
    out = F.interpolate(x, size=list(size), mode="bilinear", align_corners=False, antialias=True)
    return out.squeeze(0) if squeeze else out


def pil_to_torch(pil_image: Image.Image, resolution: tuple[int, int]) -> torch.Tensor:
    """3DGS's ``utils/general_utils.py`` ``PILtoTorch``: PIL resize (its default filter), /255, CHW."""
    resized = torch.from_numpy(np.array(pil_image.resize(resolution))) / 255.0
    return resized.permute(2, 0, 1) if resized.ndim == 3 else resized.unsqueeze(-1).permute(2, 0, 1)


def training_resolution(width: int, height: int, r: int) -> tuple[int, int]:
    """``loadCam``'s resolution for ``-r r`` (``-1`` = CMGS's default, downscale past 1600 px)."""
    if r in (1, 2, 4, 8):
        return round(width / r), round(height / r)
    if r == -1:
        global_down = width / 1600 if width > 1600 else 1
    else:
        global_down = width / r
    scale = float(global_down)
    return int(width / scale), int(height / scale)


def colmap_cameras(root: Path) -> list[tuple[str, Path, int, int]]:
    """(image_name, image_path, width, height) per camera, sorted by image_name."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    cams = []
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        path = root / "images" / os.path.basename(image.name)
        cams.append((os.path.basename(str(path)).split(".")[0], path, camera.width, camera.height))
    return sorted(cams, key=lambda c: c[0])


def blender_cameras(root: Path) -> list[tuple[str, Path, int, int]]:
    cams = []
    for split in ("train", "test"):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        for frame in meta["frames"]:
            cam_name = os.path.join(root, frame["file_path"] + ".png")
            path = Path(os.path.join(root, cam_name))
            w, h = Image.open(path).size
            cams.append((Path(cam_name).stem, path, w, h))
    return cams


def prior_paths(image_path: Path, image_name: str) -> tuple[str, str]:
    """``Camera.__init__``'s search for the depth and confidence files."""
    folder = os.path.dirname(os.path.dirname(os.path.join(image_path)))
    mode = os.path.basename(os.path.dirname(image_path))
    depth_path = conf_path = None
    if mode not in ("train", "val", "test"):
        if os.path.exists(os.path.join(folder, "depth_vggt")):
            depth_path = os.path.join(folder, "depth_vggt", image_name + "_depth.pt")
        elif os.path.exists(os.path.join(folder, "vggt", mode, "depth")):
            depth_path = os.path.join(folder, "vggt", mode, "depth", image_name + "_depth.pt")
        if os.path.exists(os.path.join(folder, "conf_vggt")):
            conf_path = os.path.join(folder, "conf_vggt", image_name + "_conf.pt")
        elif os.path.exists(os.path.join(folder, "vggt", mode, "conf")):
            conf_path = os.path.join(folder, "vggt", mode, "conf", image_name + "_conf.pt")
    else:
        if os.path.exists(os.path.join(folder, "vggt", mode, "depth")):
            depth_path = os.path.join(folder, "vggt", mode, "depth", image_name + "_depth.pt")
        if os.path.exists(os.path.join(folder, "vggt", mode, "conf")):
            conf_path = os.path.join(folder, "vggt", mode, "conf", image_name + "_conf.pt")
    if depth_path is None:
        raise CMGSLoadError("AttributeError: 'Camera' object has no attribute 'depth_vggt_path'")
    return depth_path, conf_path


def process_image(image_path: Path, resolution, depth_path, conf_path):
    """``process_image`` for the priors: (gt_image, loaded_mask, depth_vggt, conf_vggt)."""
    image = Image.open(image_path)
    bands = image.split()
    if len(bands) > 3:
        gt_image = torch.cat([pil_to_torch(b, resolution) for b in bands[:3]], dim=0)
        loaded_mask = pil_to_torch(bands[3], resolution)
    else:
        gt_image = pil_to_torch(image, resolution)
        loaded_mask = None
    _, H, W = gt_image.shape
    if loaded_mask is not None:
        loaded_mask[loaded_mask > 0.5] = 1
        loaded_mask[loaded_mask <= 0.5] = 0
    try:
        depth = tv_resize(torch.load(depth_path, weights_only=True), (H, W))
    except (ValueError, RuntimeError) as exc:
        raise CMGSLoadError(f"{type(exc).__name__}: {exc}") from None
    if depth.ndim == 2:
        depth = depth[None]
    if loaded_mask is not None:
        depth[loaded_mask == 0] = 0
    conf = None
    if conf_path is not None:
        try:
            conf = tv_resize(torch.load(conf_path, weights_only=True).float(), (H, W))
        except (ValueError, RuntimeError) as exc:
            raise CMGSLoadError(f"{type(exc).__name__}: {exc}") from None
        conf = (conf - conf.min()) / (conf.max() - conf.min())
        if loaded_mask is not None:
            conf[loaded_mask == 0] = 0.0
    return gt_image, loaded_mask, depth, conf


def load_cameras(root: Path, layout: str, r: int) -> list[dict]:
    """Every camera CMGS loads for ``train.py -s root -r r``, with its prior maps."""
    cams = colmap_cameras(root) if layout == "colmap" else blender_cameras(root)
    out = []
    for name, path, w, h in cams:
        resolution = training_resolution(w, h, r)
        depth_path, conf_path = prior_paths(path, name)
        if not os.path.exists(depth_path):
            raise CMGSLoadError(f"FileNotFoundError: {depth_path}")
        if conf_path is not None and not os.path.exists(conf_path):
            raise CMGSLoadError(f"FileNotFoundError: {conf_path}")
        gt, mask, depth, conf = process_image(path, resolution, depth_path, conf_path)
        full_mask = mask.bool() if mask is not None else torch.ones_like(gt)[0:1].bool()
        out.append(
            {
                "name": name,
                "resolution": resolution,
                "mask": full_mask,
                "depth": depth,
                "conf": conf,
            }
        )
    return out


def align_depth(depth_render: torch.Tensor, depth_vggt: torch.Tensor):
    """``train.py`` ``align_depth``: unweighted least squares of l * vggt + mu to the render."""
    mean_render = depth_render.mean()
    render_residual = depth_render - mean_render
    mean_vggt = depth_vggt.mean()
    vggt_residual = depth_vggt - mean_vggt
    l = (vggt_residual * render_residual).sum() / (vggt_residual * vggt_residual).sum()  # noqa: E741
    return l, mean_render - l * mean_vggt
