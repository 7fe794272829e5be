"""Analytic test scenes written in the real on-disk formats, with exact ground truth.

The world: the ground plane z = 0 and (by default) an axis-aligned box
standing on it (:data:`WORLDS`, built from :mod:`priorbake.scene.synthetic`'s
shapes), both textured by a smooth colour function of the world point. Every
pixel centre's ray is cast by ``priorbake.scene.synthetic.surface_maps`` (the
demo scene's ray caster), so depth and normals are exact per pixel, and images
are rendered from the same intersection (point-sampled at pixel centres, no
anti-aliasing).

Builders:
    write_colmap_scene   images/ + sparse/0 (pycolmap, .bin or .txt), optional mask/
    write_blender_scene  transforms_{split}.json + RGBA images of the box on a transparent background
    write_dtu_idr_scene  image/ + mask/ + cameras.npz (IDR world_mat_i / scale_mat_i)

Each returns a :class:`SceneInfo` with the cameras as priorbake should load
them (OpenCV axes, K with pixel centres at +0.5) and per-view ground truth.

``image_mode="inverse_depth"`` writes 16-bit RGB PNGs whose three channels
all hold ``(1 / depth - inv_min) / (inv_max - inv_min)``; a tiny ONNX model
can then turn its input into an exactly known affine map of the true inverse
depth (``SceneInfo.encode_inverse_depth`` / ``decode_inverse_depth``).

Usage from any test file::

    from tests.support.scenes import write_colmap_scene
    info = write_colmap_scene(tmp_path / "dtu" / "scan1", n_views=4)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from priorbake.geometry.cameras import camera_centers, look_at
from priorbake.scene.synthetic import Box, Ground, Shape, cast_rays, surface_maps

__all__ = [
    "BOX_MAX",
    "BOX_MIN",
    "WORLDS",
    "SceneInfo",
    "texture",
    "write_blender_scene",
    "write_colmap_scene",
    "write_dtu_idr_scene",
]

BOX_MIN = np.array([-0.5, -0.4, 0.0])
BOX_MAX = np.array([0.5, 0.4, 0.7])


@dataclass
class SceneInfo:
    """What a builder wrote, and the exact answers.

    Attributes:
        root: the scene folder.
        image_dir: folder the view names are relative to.
        names: view names in the order priorbake sorts them.
        size: (w, h) of every view.
        K: (V, 3, 3) float64, COLMAP pixel convention.
        cam_from_world: (V, 3, 4) float64, OpenCV axes.
        depth: (V, H, W) float64 z-depth at pixel centres, NaN where a ray hits nothing.
        normal: (V, H, W, 3) float64 unit normals in the camera frame, facing the camera, NaN where nothing.
        object_mask: (V, H, W) bool, pixels on the box (the mask written for DTU-style scenes).
        points3d: (P, 3) float64 sparse points, in point id order (COLMAP scenes; else (0, 3)).
        point_ids: (P,) int64 their COLMAP ids.
        points2d: per view (P_v, 2) float64 observed pixels, in point2D order.
        points_depth: per view (P_v,) float64 z-depth of the observed 3D point in that view.
        points_outlier: per view (P_v,) bool, True where the observation's pixel was moved
            off its 3D point's projection (so the true depth there differs by > 5 %).
        inv_min, inv_max: the inverse-depth encoding range (inverse_depth mode; else NaN).
        sparse_dir: the COLMAP model folder, or None.
        camera_model: COLMAP camera model name (COLMAP scenes).
        extras: builder-specific values (e.g. DTU's scale_mat).
    """

    root: Path
    image_dir: Path
    names: list[str]
    size: tuple[int, int]
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    object_mask: np.ndarray
    points3d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))
    points2d: list[np.ndarray] = field(default_factory=list)
    points_depth: list[np.ndarray] = field(default_factory=list)
    points_outlier: list[np.ndarray] = field(default_factory=list)
    inv_min: float = math.nan
    inv_max: float = math.nan
    sparse_dir: Path | None = None
    camera_model: str = "PINHOLE"
    extras: dict = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return len(self.names)

    def encode_inverse_depth(self, depth: np.ndarray) -> np.ndarray:
        """The [0, 1] value the inverse_depth images store for a depth."""
        return (1.0 / np.asarray(depth, dtype=np.float64) - self.inv_min) / (
            self.inv_max - self.inv_min
        )

    def decode_inverse_depth(self, value: np.ndarray) -> np.ndarray:
        """Inverse depth from a stored [0, 1] value (exact up to the 16-bit quantisation)."""
        return np.asarray(value, dtype=np.float64) * (self.inv_max - self.inv_min) + self.inv_min

    def camera_centers(self) -> np.ndarray:
        """(V, 3) float64."""
        return camera_centers(self.cam_from_world)


# ---------------------------------------------------------------------------
# Geometry and rendering


def texture(points: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> (..., 3) float64 RGB in [0, 1], smooth with structure at a few scales."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = 0.5 + 0.25 * np.sin(11 * x + 4 * y + 7 * z) + 0.2 * np.sin(5 * x - 13 * y + 3 * z + 1.0)
    g = (
        0.5
        + 0.25 * np.sin(-6 * x + 12 * y + 9 * z + 2.0)
        + 0.2 * np.sin(14 * x + 2 * y - 5 * z + 0.5)
    )
    b = (
        0.5
        + 0.25 * np.sin(9 * x + 9 * y - 11 * z + 4.0)
        + 0.2 * np.sin(-3 * x + 15 * y + 6 * z + 3.0)
    )
    return np.clip(np.stack([r, g, b], axis=-1), 0.0, 1.0)


#: The test worlds (:mod:`priorbake.scene.synthetic`'s shapes): the whole ground plane and the box.
_BOX = Box(tuple((BOX_MIN + BOX_MAX) / 2), tuple((BOX_MAX - BOX_MIN) / 2))
WORLDS: dict[str, tuple[Shape, ...]] = {
    "plane_box": (Ground(), _BOX),
    "plane": (Ground(),),
    "box": (_BOX,),
}


def _pixel_grid(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([jj, ii], axis=-1)  # (H, W, 2) pixel centres


def _camera_rays(camera, xy: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) camera-frame rays with z = 1, through the (possibly distorted) camera."""
    flat = np.asarray(
        camera.cam_from_img(np.ascontiguousarray(xy.reshape(-1, 2), dtype=np.float64))
    )
    return np.concatenate([flat, np.ones((flat.shape[0], 1))], axis=1).reshape(xy.shape[:-1] + (3,))


def _render_views(cameras, cam_from_world: np.ndarray, size, world: str):
    """Exact per-pixel depth, camera-frame normals, box mask, colour and world points.

    The geometry is ray cast by :func:`priorbake.scene.synthetic.surface_maps`;
    rays come from the pycolmap cameras, so distorted models are rendered
    through their distortion.

    Args:
        cameras: V pycolmap cameras (their model maps pixels to rays).
        cam_from_world: (V, 3, 4).
        world: a key of :data:`WORLDS`.
    Returns:
        dict of depth (V, H, W), normal (V, H, W, 3), on_box (V, H, W), rgb (V, H, W, 3),
        world (V, H, W, 3).
    """
    shapes = WORLDS[world]
    box = shapes.index(_BOX) if _BOX in shapes else -2
    grid = _pixel_grid(size)
    w, h = size
    out = {k: [] for k in ("depth", "normal", "on_box", "rgb", "world")}
    for camera, pose in zip(cameras, cam_from_world, strict=True):
        rays_cam = _camera_rays(camera, grid).reshape(-1, 3)
        depth, n_cam, index, dirs = surface_maps(pose, rays_cam, shapes)
        world_points = -pose[:, :3].T @ pose[:, 3] + dirs * depth[:, None]
        rgb = np.where(np.isfinite(depth)[:, None], texture(np.nan_to_num(world_points)), 0.0)
        for key, value in (
            ("depth", depth),
            ("normal", n_cam),
            ("on_box", index == box),
            ("rgb", rgb),
            ("world", world_points),
        ):
            out[key].append(value.reshape((h, w) + value.shape[1:]))
    return {k: np.stack(v) for k, v in out.items()}


def _write_png(
    path: Path, rgb01: np.ndarray, *, bits: int = 8, alpha: np.ndarray | None = None
) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    top = 255 if bits == 8 else 65535
    dtype = np.uint8 if bits == 8 else np.uint16
    channels = [rgb01[..., 2], rgb01[..., 1], rgb01[..., 0]]  # cv2 writes BGR
    if alpha is not None:
        channels.append(alpha)
    pixels = np.round(np.clip(np.stack(channels, axis=-1), 0.0, 1.0) * top).astype(dtype)
    if not cv2.imwrite(str(path), pixels):
        raise OSError(f"cv2 could not write {path}")


def _write_jpg(path: Path, rgb01: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.round(np.clip(rgb01[..., ::-1], 0.0, 1.0) * 255).astype(np.uint8)
    if not cv2.imwrite(str(path), pixels, [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"cv2 could not write {path}")


def _arc_cameras(
    n_views: int, *, radius: float, elevation_deg: float, span_deg: float, target
) -> np.ndarray:
    azimuths = np.linspace(-span_deg / 2, span_deg / 2, n_views) if n_views > 1 else np.zeros(1)
    elev = math.radians(elevation_deg)
    poses = []
    for az in np.radians(azimuths) - math.pi / 2:  # azimuth 0 looks along +y
        centre = radius * np.array(
            [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)]
        )
        poses.append(look_at(centre, target))
    return np.stack(poses)


def _colmap_camera(camera_model: str, size, camera_id: int = 1):
    import pycolmap

    w, h = size
    f = 0.8 * max(w, h)
    cx, cy = w / 2 + 0.3, h / 2 - 0.2
    params = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [f, 1.03 * f, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, 0.04],
        "RADIAL": [f, cx, cy, 0.04, -0.01],
        "OPENCV": [f, 1.03 * f, cx, cy, 0.04, -0.01, 0.001, -0.002],
    }
    if camera_model not in params:
        raise ValueError(f"camera_model: expected one of {sorted(params)}, got {camera_model!r}")
    return pycolmap.Camera(
        model=camera_model, width=w, height=h, params=params[camera_model], camera_id=camera_id
    )


def _pinhole_K(camera) -> np.ndarray:
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


# ---------------------------------------------------------------------------
# COLMAP


def _sample_sparse(rng, cameras, poses, size, n_points, shapes):
    """Random visible surface points with their exact tracks: list of (xyz, [(view, xy, z), ...])."""
    w, h = size
    n_views = len(cameras)
    points = []
    attempts = 0
    while len(points) < n_points and attempts < 50 * n_points + 100:
        attempts += 1
        v = int(rng.integers(n_views))
        xy = rng.uniform([0, 0], [w, h])
        R, t = poses[v][:, :3], poses[v][:, 3]
        centre = -R.T @ t
        ray = _camera_rays(cameras[v], xy[None])[0] @ R
        t_hit = cast_rays(centre, ray[None], shapes)[0][0]
        if not np.isfinite(t_hit):
            continue
        xyz = centre + ray * t_hit
        track = []
        for u in range(n_views):
            Ru, tu = poses[u][:, :3], poses[u][:, 3]
            cam = Ru @ xyz + tu
            if cam[2] <= 1e-6:
                continue
            xy_u = np.asarray(cameras[u].img_from_cam(cam[None], check_cheirality=False)).reshape(2)
            if not (0.5 <= xy_u[0] <= w - 0.5 and 0.5 <= xy_u[1] <= h - 0.5):
                continue
            # Visible when the ray through the projection hits nothing nearer (exact occlusion test).
            ray_u = _camera_rays(cameras[u], xy_u[None])[0] @ Ru
            t_u = cast_rays(-Ru.T @ tu, ray_u[None], shapes)[0][0]
            if abs(t_u - cam[2]) <= 1e-6 * cam[2]:
                track.append((u, xy_u, cam[2]))
        if len(track) >= 2:
            points.append((xyz, track))
    return points


def write_colmap_scene(
    root: str | Path,
    *,
    n_views: int = 6,
    size: tuple[int, int] = (64, 48),
    text: bool = False,
    sparse_subdir: str = "sparse/0",
    camera_model: str = "PINHOLE",
    image_mode: str = "texture",
    image_format: str = "png",
    geometry: str = "plane_box",
    n_points: int = 120,
    outlier_fraction: float = 0.0,
    unmatched_keypoints: int = 5,
    with_masks: bool = False,
    shared_camera: bool = True,
    seed: int = 0,
) -> SceneInfo:
    """Write an analytic COLMAP scene: ``images/NNNN.png`` and a pycolmap model.

    Cameras sit on a 120-degree arc (radius 3.5, 45 degrees up) looking at the
    box; every pixel sees the ground plane or the box, so depth is finite
    everywhere. Sparse points are random visible surface points with exact
    tracks (length >= 2); each image also gets ``unmatched_keypoints``
    keypoints without a 3D point. With ``outlier_fraction`` > 0, that fraction
    of observations has its pixel moved to a random place where the true
    depth differs by more than 5 % (the 3D point and its depth stay).

    Args:
        root: scene folder (created).
        n_views: number of images.
        size: (w, h).
        text: write ``.txt`` instead of ``.bin``.
        sparse_subdir: ``"sparse/0"`` or ``"sparse"``.
        camera_model: PINHOLE, SIMPLE_PINHOLE, or a distorted model (SIMPLE_RADIAL, RADIAL,
            OPENCV) whose images are rendered through the distortion.
        image_mode: ``"texture"`` (8-bit RGB) or ``"inverse_depth"`` (16-bit RGB encoding 1/depth).
        image_format: ``"png"``, or ``"jpg"`` (8-bit JPEG, quality 95, as most captures are;
            inverse depth then has 8 bits).
        geometry: ``"plane_box"`` or ``"plane"``.
        n_points: sparse points to write.
        outlier_fraction: fraction of observations made wrong.
        with_masks: also write ``mask/NNNN.png`` (255 on the box).
        shared_camera: one camera for all images (else one per image, same intrinsics).
        seed: random seed for the sparse points.
    """
    import pycolmap

    if image_mode not in ("texture", "inverse_depth"):
        raise ValueError(f"image_mode: expected 'texture' or 'inverse_depth', got {image_mode!r}")
    if geometry not in ("plane_box", "plane"):
        raise ValueError(f"geometry: expected 'plane_box' or 'plane', got {geometry!r}")
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format: expected 'png' or 'jpg', got {image_format!r}")
    root = Path(root)
    rng = np.random.default_rng(seed)
    poses = _arc_cameras(
        n_views, radius=3.5, elevation_deg=45.0, span_deg=120.0, target=(0.0, 0.0, 0.3)
    )
    cameras = [
        _colmap_camera(camera_model, size, 1 if shared_camera else i + 1) for i in range(n_views)
    ]
    gt = _render_views(cameras, poses, size, geometry)
    if not np.all(np.isfinite(gt["depth"])):
        raise AssertionError(
            "test scene: some pixels see no surface; use a wider image or other size"
        )
    names = [f"{i:04d}.{image_format}" for i in range(n_views)]
    image_dir = root / "images"
    inv = 1.0 / gt["depth"]
    inv_min, inv_max = float(inv.min()), float(inv.max())
    for i, name in enumerate(names):
        if image_mode == "texture":
            rgb, bits = gt["rgb"][i], 8
        else:
            value = (inv[i] - inv_min) / (inv_max - inv_min)
            rgb, bits = np.repeat(value[..., None], 3, axis=2), 16
        if image_format == "jpg":
            _write_jpg(image_dir / name, rgb)
        else:
            _write_png(image_dir / name, rgb, bits=bits)
        if with_masks:
            mask = gt["on_box"][i].astype(np.float64)
            (root / "mask").mkdir(parents=True, exist_ok=True)
            mask_name = Path(name).with_suffix(".png").name
            cv2.imwrite(str(root / "mask" / mask_name), np.round(mask * 255).astype(np.uint8))

    sparse = _sample_sparse(rng, cameras, poses, size, n_points, WORLDS[geometry])
    # Observations per view, in point order; outliers move the pixel, keep the 3D point.
    per_view = [[] for _ in range(n_views)]  # (point index, xy, depth, outlier)
    w, h = size
    for p, (_xyz, track) in enumerate(sparse):
        for u, xy, z in track:
            outlier = False
            if outlier_fraction > 0 and rng.random() < outlier_fraction:
                for _ in range(100):
                    xy_new = rng.uniform([0.5, 0.5], [w - 0.5, h - 0.5])
                    j, i = int(xy_new[0]), int(xy_new[1])
                    if abs(gt["depth"][u, i, j] - z) > 0.05 * z:
                        xy, outlier = xy_new, True
                        break
            per_view[u].append((p, np.asarray(xy, float), float(z), outlier))

    rec = pycolmap.Reconstruction()
    for camera in ({c.camera_id: c for c in cameras}).values():
        rec.add_camera_with_trivial_rig(camera)
    obs_index: dict[tuple[int, int], int] = {}
    for u in range(n_views):
        keypoints = [xy for _, xy, _, _ in per_view[u]]
        keypoints += list(
            rng.uniform([0.5, 0.5], [w - 0.5, h - 0.5], size=(unmatched_keypoints, 2))
        )
        for k, (p, _, _, _) in enumerate(per_view[u]):
            obs_index[(p, u)] = k
        image = pycolmap.Image(
            name=names[u],
            keypoints=np.array(keypoints, dtype=np.float64).reshape(-1, 2),
            camera_id=cameras[u].camera_id,
            image_id=u + 1,
        )
        R, t = poses[u][:, :3], poses[u][:, 3]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    point_ids = []
    for p, (xyz, track) in enumerate(sparse):
        elements = pycolmap.Track()
        for u, _, _ in track:
            elements.add_element(u + 1, obs_index[(p, u)])
        colour = np.round(texture(xyz) * 255).astype(np.uint8)
        point_ids.append(rec.add_point3D(xyz, elements, colour))
    sparse_dir = root / sparse_subdir
    sparse_dir.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(sparse_dir))
    else:
        rec.write(str(sparse_dir))

    return SceneInfo(
        root=root,
        image_dir=image_dir,
        names=names,
        size=tuple(size),
        K=np.stack([_pinhole_K(c) for c in cameras]),
        cam_from_world=poses,
        depth=gt["depth"],
        normal=gt["normal"],
        object_mask=gt["on_box"],
        points3d=np.array([xyz for xyz, _ in sparse], dtype=np.float64).reshape(-1, 3),
        point_ids=np.array(point_ids, dtype=np.int64),
        points2d=[
            np.array([o[1] for o in obs], dtype=np.float64).reshape(-1, 2) for obs in per_view
        ],
        points_depth=[np.array([o[2] for o in obs], dtype=np.float64) for obs in per_view],
        points_outlier=[np.array([o[3] for o in obs], dtype=bool) for obs in per_view],
        inv_min=inv_min if image_mode == "inverse_depth" else math.nan,
        inv_max=inv_max if image_mode == "inverse_depth" else math.nan,
        sparse_dir=sparse_dir,
        camera_model=camera_model,
        extras={"cameras": cameras, "image_mode": image_mode, "geometry": geometry},
    )


# ---------------------------------------------------------------------------
# Blender


_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def write_blender_scene(
    root: str | Path,
    *,
    n_views: int = 4,
    size: tuple[int, int] = (40, 32),
    split: str = "train",
    with_extension: bool = True,
    intrinsics: str = "angle",
    index_step: int = 5,
) -> SceneInfo:
    """Write a Blender-format split: ``transforms_{split}.json`` and ``{split}/r_{k}.png`` (RGBA).

    The box alone (no ground) on a transparent background, cameras on a ring
    around it (radius 4, 30 degrees up). Frames are ``r_0, r_5, r_10, ...``
    (``index_step``), so name order with numbers compared numerically is frame
    order. Colour is the texture where alpha is 1, black where it is 0.

    Args:
        intrinsics: ``"angle"`` (camera_angle_x; fx = fy, principal point at the centre) or
            ``"fl"`` (fl_x, fl_y, cx, cy, w, h with fx != fy and an off-centre principal point).
        with_extension: write ``file_path`` as ``./train/r_0.png`` instead of ``./train/r_0``.
    Returns:
        SceneInfo; depth and normal are NaN off the box; object_mask is the alpha mask.
    """
    import pycolmap

    if intrinsics not in ("angle", "fl"):
        raise ValueError(f"intrinsics: expected 'angle' or 'fl', got {intrinsics!r}")
    root = Path(root)
    w, h = size
    offset = {"train": 0.0, "test": 17.0, "val": 31.0}.get(
        split, 7.0
    )  # different splits, different views
    azimuths = np.radians(offset + np.arange(n_views) * 360.0 / n_views)
    elev = math.radians(30.0)
    target = (BOX_MIN + BOX_MAX) / 2
    directions = np.stack(
        [
            np.cos(elev) * np.cos(azimuths),
            np.cos(elev) * np.sin(azimuths),
            np.full(n_views, np.sin(elev)),
        ],
        axis=1,
    )
    poses = np.stack([look_at(target + 4.0 * d, target) for d in directions])
    meta: dict = {}
    if intrinsics == "angle":
        angle_x = 0.5
        fx = 0.5 * w / math.tan(0.5 * angle_x)
        K = np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1.0]])
        meta["camera_angle_x"] = angle_x
    else:
        fx, fy, cx, cy = 1.9 * w, 2.0 * w, w / 2 + 1.25, h / 2 - 0.75
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        meta.update(fl_x=fx, fl_y=fy, cx=cx, cy=cy, w=w, h=h)
    camera = pycolmap.Camera(
        model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )
    gt = _render_views([camera] * n_views, poses, size, "box")
    frames, names = [], []
    for i in range(n_views):
        stem = f"{split}/r_{i * index_step}"
        names.append(f"{stem}.png")
        alpha = gt["on_box"][i].astype(np.float64)
        _write_png(
            root / f"{stem}.png", np.where(alpha[..., None] > 0, gt["rgb"][i], 0.0), alpha=alpha
        )
        world_from_cam = np.eye(4)
        R, t = poses[i][:, :3], poses[i][:, 3]
        world_from_cam[:3, :3] = R.T
        world_from_cam[:3, 3] = -R.T @ t
        # OpenCV -> OpenGL camera axes (the flip is its own inverse).
        transform = world_from_cam @ _GL_TO_CV
        frames.append(
            {
                "file_path": f"./{stem}.png" if with_extension else f"./{stem}",
                "rotation": 0.0,
                "transform_matrix": transform.tolist(),
            }
        )
    meta["frames"] = frames
    root.mkdir(parents=True, exist_ok=True)
    (root / f"transforms_{split}.json").write_text(json.dumps(meta, indent=2))
    return SceneInfo(
        root=root,
        image_dir=root,
        names=names,
        size=tuple(size),
        K=np.repeat(K[None], n_views, axis=0),
        cam_from_world=poses,
        depth=gt["depth"],
        normal=gt["normal"],
        object_mask=gt["on_box"],
        extras={"transforms": [f["transform_matrix"] for f in frames]},
    )


# ---------------------------------------------------------------------------
# DTU (IDR cameras.npz)


def write_dtu_idr_scene(
    root: str | Path,
    *,
    n_views: int = 5,
    size: tuple[int, int] = (48, 36),
    with_scale_mat: bool = True,
    image_dir_name: str = "image",
    mask_names: str = "short",
) -> SceneInfo:
    """Write a DTU scan the IDR way: ``image/000000.png``, ``mask/000.png``, ``cameras.npz``.

    The analytic scene lives in the normalised frame (what priorbake loads);
    the file's ``world_mat_i`` are in a "millimetre" frame related to it by
    ``scale_mat`` (scale 300, offset (10, -20, 600)), each multiplied by an
    arbitrary non-zero factor (negative for view 1) as real projection
    matrices are only defined up to scale. The file's K uses integer pixel
    centres (cx - 0.5, cy - 0.5 of the returned K).

    Args:
        with_scale_mat: write ``scale_mat_i`` (else the frames coincide).
        image_dir_name: ``"image"`` (IDR) or ``"images"`` (2DGS).
        mask_names: ``"short"`` (``000.png``) or ``"same"`` (the image's own name).
    """
    import pycolmap

    root = Path(root)
    w, h = size
    poses = _arc_cameras(
        n_views, radius=3.0, elevation_deg=40.0, span_deg=90.0, target=(0.0, 0.0, 0.3)
    )
    f = 0.85 * max(w, h)
    K = np.array([[f, 0, w / 2 - 0.35], [0, 1.02 * f, h / 2 + 0.4], [0, 0, 1.0]])
    camera = pycolmap.Camera(
        model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )
    gt = _render_views([camera] * n_views, poses, size, "plane_box")
    if not np.all(np.isfinite(gt["depth"])):
        raise AssertionError("test scene: some pixels see no surface")
    scale_mat = np.eye(4)
    if with_scale_mat:
        scale_mat[:3, :3] *= 300.0
        scale_mat[:3, 3] = (10.0, -20.0, 600.0)
    K_idr = K.copy()
    K_idr[:2, 2] -= 0.5
    arrays, names = {}, []
    factors = [1.7, -2.5, 0.01, 1.0, 3.0]
    for i in range(n_views):
        cam_from_mm = np.eye(4)
        cam_from_mm[:3, :] = poses[i]
        cam_from_mm = cam_from_mm @ np.linalg.inv(scale_mat)
        world_mat = np.eye(4)
        world_mat[:3, :] = factors[i % len(factors)] * (K_idr @ cam_from_mm[:3, :])
        arrays[f"world_mat_{i}"] = world_mat
        if with_scale_mat:
            arrays[f"scale_mat_{i}"] = scale_mat
        name = f"{i:06d}.png"
        names.append(name)
        _write_png(root / image_dir_name / name, gt["rgb"][i])
        mask_name = f"{i:03d}.png" if mask_names == "short" else name
        (root / "mask").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "mask" / mask_name), gt["on_box"][i].astype(np.uint8) * 255)
    np.savez(root / "cameras.npz", **arrays)
    return SceneInfo(
        root=root,
        image_dir=root / image_dir_name,
        names=names,
        size=tuple(size),
        K=np.repeat(K[None], n_views, axis=0),
        cam_from_world=poses,
        depth=gt["depth"],
        normal=gt["normal"],
        object_mask=gt["on_box"],
        extras={"scale_mat": scale_mat},
    )
