"""A deterministic synthetic scene with exact ground truth, for the demo and the tests.

The scene is a textured ground square with a sphere, a box, a cylinder and a
small sphere on it, seen by a ring of cameras looking at the centre. Images are
ray cast analytically in numpy (nearest hit of ray-plane, ray-sphere, ray-box
and ray-cylinder intersections). Albedo is solid 3-D value noise of the world
point, so every view sees the same texture at the same surface point; the
octaves finer than about two pixels are faded out per pixel (from the pixel's
footprint on the surface) so that one ray per pixel does not alias. Shading is
a mild view-independent Lambertian term, so the images are photo-consistent.

The world is a tuple of shapes (:data:`DEMO_WORLD`; :class:`Ground`, :class:`Sphere`,
:class:`Box`, :class:`Cylinder`) that :func:`cast_rays` and :func:`surface_maps` ray cast
exactly; the tests' scene writers build their own worlds from the same shapes.

Layout written under ``root`` (the COLMAP layout ``load_scene`` reads)::

    images/0000.png ...        8-bit RGB
    sparse/0/                  COLMAP binary model, one PINHOLE camera, posed
                               images, sparse points with their tracks
    depth_gt/0000.npy ...      (H, W) float32 z-depth, NaN where no surface (sky)
    normal_gt/0000.npy ...     (H, W, 3) float32 unit normals, OpenCV camera
                               frame, facing the camera, NaN where no surface
    mask/0000.png ...          255 where a surface is seen (ground or object)
    synthetic.json             the generator's parameters

World axes: z up, the ground is z = 0.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from priorbake.geometry.cameras import look_at

__all__ = [
    "DEMO_WORLD",
    "SYNTHETIC_VERSION",
    "Box",
    "Cylinder",
    "Ground",
    "Shape",
    "Sphere",
    "cast_rays",
    "generate_scene",
    "render_view",
    "ring_cameras",
    "surface_maps",
]

SYNTHETIC_VERSION = 1

_GROUND_HALF = 2.8
_TARGET = np.array([0.0, 0.0, 0.35])
_LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])

#: Each shape of the demo world's base colour (RGB) and texture offset, in
#: :data:`DEMO_WORLD`'s order.
_LOOKS = (
    ((0.85, 0.8, 0.75), 0.0),
    ((0.95, 0.55, 0.35), 11.0),
    ((0.45, 0.85, 0.55), 23.0),
    ((0.4, 0.6, 0.95), 37.0),
    ((0.9, 0.85, 0.4), 53.0),
)
_SKY = np.array([0.78, 0.86, 0.95])

# value-noise octaves: base frequency (cycles per scene unit) and amplitude decay
_BASE_FREQUENCY = 3.0
_OCTAVES = 6
_GAIN = 0.9


def _hash_table(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random(1 << 16).astype(np.float32)


def _lattice(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, table: np.ndarray) -> np.ndarray:
    # a mixing hash of the lattice coordinates; uint64 arithmetic wraps by design
    h = (
        (ix.astype(np.uint64) * np.uint64(0x9E3779B1))
        ^ (iy.astype(np.uint64) * np.uint64(0x85EBCA77))
        ^ (iz.astype(np.uint64) * np.uint64(0xC2B2AE3D))
    )
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2C1B3C6D)
    h ^= h >> np.uint64(12)
    return table[(h & np.uint64(0xFFFF)).astype(np.intp)]


def _value_noise(p: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Trilinear value noise in [0, 1] at points p (N, 3) -> (N,)."""
    base = np.floor(p)
    f = (p - base).astype(np.float32)
    u = f * f * (3.0 - 2.0 * f)
    i = base.astype(np.int64)
    ix, iy, iz = i[:, 0], i[:, 1], i[:, 2]
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    out = np.zeros(len(p), dtype=np.float32)
    for dz in (0, 1):
        wz = uz if dz else 1.0 - uz
        for dy in (0, 1):
            wy = uy if dy else 1.0 - uy
            wyz = wy * wz
            for dx in (0, 1):
                wx = ux if dx else 1.0 - ux
                out += wx * wyz * _lattice(ix + dx, iy + dy, iz + dz, table)
    return out


def _texture(
    points: np.ndarray, footprint: np.ndarray, offset: float, table: np.ndarray
) -> np.ndarray:
    """Band-limited multi-octave noise in [0, 1] at world points (N, 3).

    An octave of wavelength L gets full weight where L >= 4 footprints and none
    where L <= 2 footprints, so nothing finer than two pixels reaches the image.
    """
    total = np.zeros(len(points), dtype=np.float32)
    norm = np.zeros(len(points), dtype=np.float32)
    amplitude = 1.0
    for k in range(_OCTAVES):
        freq = _BASE_FREQUENCY * (2.0**k)
        weight = (
            np.clip(1.0 / (freq * footprint) / 2.0 - 1.0, 0.0, 1.0).astype(np.float32) * amplitude
        )
        active = weight > 0
        if not active.any():
            break
        q = points[active] * freq + (offset + 7.3 * k)
        n = _value_noise(q, table)
        total[active] += weight[active] * n
        norm[active] += weight[active]
        amplitude *= _GAIN
    # normalising by the weights keeps the contrast where fine octaves fade out
    out = np.where(norm > 0, total / np.maximum(norm, 1e-6), 0.5)
    # stretch the (centrally concentrated) sum of octaves back towards [0, 1]
    return np.clip(0.5 + 1.8 * (out - 0.5), 0.0, 1.0)


def ring_cameras(n_views: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The demo's cameras: a ring around the objects, alternating in height, looking at the centre.

    Args:
        n_views: number of cameras.
        size: ``(width, height)``.
    Returns:
        K (3, 3) float64 and cam_from_world (V, 3, 4) float64.
    """
    w, h = size
    f = 0.95 * w
    K = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    poses = np.zeros((n_views, 3, 4))
    for i in range(n_views):
        angle = 2.0 * math.pi * i / n_views
        height = 2.6 + (0.3 if i % 2 else -0.3)
        centre = np.array([4.0 * math.cos(angle), 4.0 * math.sin(angle), height])
        poses[i] = look_at(centre, _TARGET)
    return K, poses


@dataclass(frozen=True)
class Ground:
    """The ground z = 0, seen from above: a square of half-size ``half`` around the origin,
    or the whole plane when ``half`` is None."""

    half: float | None = None


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Box:
    """A box of half-extents ``half`` around ``centre``, turned by ``yaw`` (radians) about z."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder around ``axis_xy`` from z = ``z_range[0]`` up, closed by a top cap."""

    axis_xy: tuple[float, float]
    radius: float
    z_range: tuple[float, float]


Shape = Ground | Sphere | Box | Cylinder

_EPS = 1e-6


def _ground(
    origin: np.ndarray, dirs: np.ndarray, shape: Ground
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[2] / dirs[:, 2]
    ok = (dirs[:, 2] < 0) & (t > _EPS)
    if shape.half is not None:
        p = origin + t[:, None] * dirs
        ok &= (np.abs(p[:, 0]) <= shape.half) & (np.abs(p[:, 1]) <= shape.half)
    yield np.where(ok, t, np.inf), np.array([0.0, 0.0, 1.0])


def _sphere(
    origin: np.ndarray, dirs: np.ndarray, shape: Sphere
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    centre = np.asarray(shape.centre, dtype=np.float64)
    a = np.einsum("ij,ij->i", dirs, dirs)
    oc = origin - centre
    b = 2.0 * dirs @ oc
    c = oc @ oc - shape.radius * shape.radius
    disc = b * b - 4.0 * a * c
    ok = disc > 0
    t = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), np.inf)
    t = np.where(t > _EPS, t, np.inf)
    nrm = (origin + t[:, None] * dirs - centre) / shape.radius
    yield t, np.nan_to_num(nrm)


def _box(
    origin: np.ndarray, dirs: np.ndarray, shape: Box
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    # Slab test in the box's own frame; a ray parallel to a slab through its edge
    # gives 0 * inf = NaN, which must neither enter nor leave the slab.
    n = len(dirs)
    half = np.asarray(shape.half, dtype=np.float64)
    cz, sz = math.cos(shape.yaw), math.sin(shape.yaw)
    box_from_world = np.array([[cz, sz, 0.0], [-sz, cz, 0.0], [0.0, 0.0, 1.0]])
    o_local = box_from_world @ (origin - np.asarray(shape.centre, dtype=np.float64))
    d_local = dirs @ box_from_world.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_local
        t0 = (-half - o_local) * inv
        t1 = (half - o_local) * inv
    t_near = np.minimum(t0, t1)
    t_far = np.maximum(t0, t1)
    t_near = np.where(np.isnan(t_near), -np.inf, t_near)
    t_far = np.where(np.isnan(t_far), np.inf, t_far)
    t_enter = t_near.max(axis=1)
    axis = t_near.argmax(axis=1)
    t_exit = t_far.min(axis=1)
    ok = (t_enter <= t_exit) & (t_enter > _EPS)
    nrm_local = np.zeros((n, 3))
    nrm_local[np.arange(n), axis] = -np.sign(d_local[np.arange(n), axis])
    yield np.where(ok, t_enter, np.inf), nrm_local @ box_from_world


def _cylinder(
    origin: np.ndarray, dirs: np.ndarray, shape: Cylinder
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    n = len(dirs)
    axis_xy = np.asarray(shape.axis_xy, dtype=np.float64)
    radius = shape.radius
    z0, z1 = shape.z_range
    oxy = origin[:2] - axis_xy
    dxy = dirs[:, :2]
    a2 = np.einsum("ij,ij->i", dxy, dxy)
    b2 = 2.0 * dxy @ oxy
    c2 = oxy @ oxy - radius * radius
    disc = b2 * b2 - 4.0 * a2 * c2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b2 - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a2)
    z = origin[2] + t * dirs[:, 2]
    ok = (disc > 0) & (a2 > 1e-12) & (t > _EPS) & (z >= z0) & (z <= z1)
    p = origin + np.where(ok, t, 0.0)[:, None] * dirs
    nrm = np.zeros((n, 3))
    nrm[:, :2] = (p[:, :2] - axis_xy) / radius
    yield np.where(ok, t, np.inf), nrm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z1 - origin[2]) / dirs[:, 2]
    p = origin + np.nan_to_num(t)[:, None] * dirs
    ok = (t > _EPS) & (np.sum((p[:, :2] - axis_xy) ** 2, axis=1) <= radius * radius)
    yield np.where(ok, t, np.inf), np.array([0.0, 0.0, 1.0])


#: The demo world, in ray-casting order (an earlier shape wins a tie).
DEMO_WORLD: tuple[Shape, ...] = (
    Ground(half=_GROUND_HALF),
    Sphere((-0.75, -0.45, 0.5), 0.5),
    Sphere((-0.15, -1.35, 0.25), 0.25),
    Box((0.8, -0.3, 0.4), (0.38, 0.3, 0.4), math.radians(30.0)),
    Cylinder((0.15, 0.9), 0.38, (0.0, 1.0)),
)

#: A shape's intersection: (origin, dirs, shape) -> per surface, (t (N,), outward
#: normal (N, 3) or (3,)).
_Hits = Callable[[np.ndarray, np.ndarray, Any], Iterator[tuple[np.ndarray, np.ndarray]]]
_HITS: dict[type, _Hits] = {Ground: _ground, Sphere: _sphere, Box: _box, Cylinder: _cylinder}


def cast_rays(
    origin: np.ndarray, dirs: np.ndarray, shapes: Sequence[Shape]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of the rays ``origin + t dirs`` with ``shapes``.

    Args:
        origin: (3,) world ray origin. dirs: (N, 3) world directions (any length).
        shapes: the world; on a tie the earlier shape wins.
    Returns:
        t (N,) ray parameter of the hit (inf for none), normal (N, 3) outward unit
        world normal of the surface hit (0 for none), shape (N,) int64 index into
        ``shapes`` (-1 for none).
    """
    origin = np.asarray(origin, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = len(dirs)
    t_best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    index = np.full(n, -1, dtype=np.int64)
    for k, shape in enumerate(shapes):
        for t, nrm in _HITS[type(shape)](origin, dirs, shape):
            better = t < t_best
            t_best[better] = t[better]
            normal[better] = nrm[better] if nrm.ndim == 2 else nrm
            index[better] = k
    return t_best, normal, index


def surface_maps(
    cam_from_world: np.ndarray, rays_cam: np.ndarray, shapes: Sequence[Shape]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact z-depth and camera-frame normals along camera rays.

    Args:
        cam_from_world: (3, 4) ``[R|t]``.
        rays_cam: (N, 3) camera-frame rays scaled to z = 1 (so the ray parameter is z-depth).
        shapes: the world (see :func:`cast_rays`).
    Returns:
        depth (N,) float64 z-depth, NaN where no surface; normal (N, 3) float64 unit
        normals in the camera frame facing the camera, NaN where no surface; shape (N,)
        int64 index of the shape hit (-1 none); dirs (N, 3) the world ray directions.
    """
    R = cam_from_world[:, :3]
    centre = -R.T @ cam_from_world[:, 3]
    dirs = rays_cam @ R  # rows: R^T d
    t, normal_world, index = cast_rays(centre, dirs, shapes)
    hit = index >= 0
    return np.where(hit, t, np.nan), _camera_normals(normal_world, R, rays_cam, hit), index, dirs


def _camera_normals(
    normal_world: np.ndarray, R: np.ndarray, rays_cam: np.ndarray, hit: np.ndarray
) -> np.ndarray:
    """(N, 3) camera-frame normals turned to face the camera, NaN where no hit."""
    n_cam = normal_world @ R.T
    facing = np.einsum("ij,ij->i", n_cam, rays_cam) > 0
    n_cam[facing] *= -1.0
    n_cam[~hit] = np.nan
    return n_cam


def render_view(
    K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int], *, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray cast one view of the scene.

    Args:
        K: (3, 3) intrinsics (pixel centres at +0.5).
        cam_from_world: (3, 4) ``[R|t]``.
        size: ``(width, height)``.
        seed: texture seed.
    Returns:
        rgb (H, W, 3) uint8, depth (H, W) float32 z-depth (NaN on sky),
        normal (H, W, 3) float32 OpenCV camera frame facing the camera (NaN on sky).
    """
    w, h = size
    K = np.asarray(K, dtype=np.float64)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    if K.shape != (3, 3) or cam_from_world.shape != (3, 4):
        raise ValueError(
            f"render_view: expected K (3, 3) and cam_from_world (3, 4), got {K.shape} and "
            f"{cam_from_world.shape}"
        )
    R = cam_from_world[:, :3]
    centre = -R.T @ cam_from_world[:, 3]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(w * h)], axis=1)
    rays_cam = pix @ np.linalg.inv(K).T  # z = 1, so the ray parameter is the z-depth
    dirs = rays_cam @ R  # rows: R^T d
    t, normal_world, index = cast_rays(centre, dirs, DEMO_WORLD)
    hit = index >= 0
    colour = np.array([look[0] for look in _LOOKS])[index]
    offset = np.array([look[1] for look in _LOOKS])[index]

    table = _hash_table(seed)
    rgb = np.broadcast_to(_SKY, (w * h, 3)).copy()
    # the sky brightens towards the horizon, a smooth function of direction only
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb *= (0.92 + 0.08 * (1.0 - np.clip(unit[:, 2], 0.0, 1.0)))[:, None]

    th = t[hit]
    points = centre + th[:, None] * dirs[hit]
    nw = normal_world[hit]
    cos_incidence = np.abs(np.einsum("ij,ij->i", nw, unit[hit]))
    footprint = th / K[0, 0] / np.maximum(cos_incidence, 0.2)
    albedo_noise = np.zeros(len(th), dtype=np.float32)
    for off in np.unique(offset[hit]):
        sel = offset[hit] == off
        albedo_noise[sel] = _texture(points[sel], footprint[sel], float(off), table)
    shade = 0.6 + 0.4 * np.clip(nw @ _LIGHT, 0.0, 1.0)
    rgb[hit] = colour[hit] * (0.12 + 0.88 * albedo_noise[:, None]) * shade[:, None]
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)

    depth = np.where(hit, t, np.nan).astype(np.float32).reshape(h, w)
    n_cam = _camera_normals(normal_world, R, rays_cam, hit)
    return rgb8, depth, n_cam.astype(np.float32).reshape(h, w, 3)


def _sparse_points(
    K: np.ndarray,
    poses: np.ndarray,
    depths: list[np.ndarray],
    per_view: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, list[list[tuple[int, np.ndarray]]]]:
    """Surface points sampled from each view's GT depth, with the views that see them.

    Visibility is exact: the point projects inside the view and the first
    surface the view's ray towards it hits is the point itself.
    """
    h, w = depths[0].shape
    points: list[np.ndarray] = []
    for v, depth in enumerate(depths):
        valid = np.flatnonzero(np.isfinite(depth.ravel()))
        if len(valid) == 0:
            continue
        pick = np.sort(rng.choice(valid, size=min(per_view, len(valid)), replace=False))
        rows, cols = np.divmod(pick, w)
        z = depth.ravel()[pick].astype(np.float64)
        pix = np.stack([cols + 0.5, rows + 0.5, np.ones_like(z)], axis=1)
        cam = (pix @ np.linalg.inv(K).T) * z[:, None]
        R, t = poses[v, :, :3], poses[v, :, 3]
        points.append((cam - t) @ R)  # world = R^T (cam - t)
    xyz = np.concatenate(points) if points else np.zeros((0, 3))
    tracks: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(len(xyz))]
    for v in range(len(depths)):
        cam = xyz @ poses[v, :, :3].T + poses[v, :, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = (cam @ K.T)[:, :2] / z[:, None]
        inside = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        idx = np.flatnonzero(inside)
        centre = -poses[v, :, :3].T @ poses[v, :, 3]
        t_hit, _, _ = cast_rays(centre, xyz[idx] - centre, DEMO_WORLD)
        seen = np.abs(t_hit - 1.0) < 1e-6
        for p, ok in zip(idx, seen, strict=True):
            if ok:
                tracks[p].append((v, xy[p]))
    keep = [i for i, tr in enumerate(tracks) if len(tr) >= 2]
    return xyz[keep], [tracks[i] for i in keep]


def _write_colmap(
    sparse_dir: Path,
    K: np.ndarray,
    poses: np.ndarray,
    size: tuple[int, int],
    names: list[str],
    xyz: np.ndarray,
    tracks: list[list[tuple[int, np.ndarray]]],
    colours: np.ndarray,
) -> None:
    import pycolmap

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=size[0],
        height=size[1],
        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        camera_id=1,
    )
    rec.add_camera_with_trivial_rig(camera)
    # each image's observations, in point order, so the track's point2D index is known
    per_image: list[list[np.ndarray]] = [[] for _ in names]
    elements: list[list[tuple[int, int]]] = []
    for observations in tracks:
        el = []
        for v, xy in observations:
            el.append((v, len(per_image[v])))
            per_image[v].append(xy)
        elements.append(el)
    for v, name in enumerate(names):
        image = pycolmap.Image(name=name, camera_id=1, image_id=v + 1)
        image.points2D = pycolmap.Point2DList(
            [pycolmap.Point2D(np.asarray(xy, dtype=np.float64)) for xy in per_image[v]]
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(poses[v, :, :3]), poses[v, :, 3].copy())
        rec.add_image_with_trivial_frame(image, pose)
    for p, el in enumerate(elements):
        track = pycolmap.Track()
        for v, idx in el:
            track.add_element(v + 1, idx)
        rec.add_point3D(xyz[p], track, colours[p])
    sparse_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(sparse_dir))


def generate_scene(
    root: Path,
    *,
    n_views: int = 24,
    size: tuple[int, int] = (320, 240),
    seed: int = 0,
    points_per_view: int = 200,
) -> Path:
    """Write the synthetic scene under ``root`` and return ``root``.

    The output is a function of the arguments only (same bytes every run).

    Args:
        root: the scene folder (created; existing generated files are overwritten).
        n_views: cameras on the ring (the demo uses 16 to 32).
        size: ``(width, height)`` of every image.
        seed: texture and sparse-point seed.
        points_per_view: sparse points sampled from each view's surfaces.
    Returns:
        ``root`` as a Path.
    """
    root = Path(root)
    w, h = (int(size[0]), int(size[1]))
    if n_views < 2:
        raise ValueError(f"generate_scene: n_views must be at least 2, got {n_views}")
    if w < 16 or h < 16:
        raise ValueError(f"generate_scene: size must be at least 16x16, got {w}x{h}")
    K, poses = ring_cameras(n_views, (w, h))
    names = [f"{i:04d}.png" for i in range(n_views)]
    for sub in ("images", "depth_gt", "normal_gt", "mask"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    depths = []
    images = []
    for i, name in enumerate(names):
        rgb, depth, normal = render_view(K, poses[i], (w, h), seed=seed)
        stem = Path(name).stem
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        np.save(root / "depth_gt" / f"{stem}.npy", depth)
        np.save(root / "normal_gt" / f"{stem}.npy", normal)
        cv2.imwrite(
            str(root / "mask" / f"{stem}.png"),
            np.where(np.isfinite(depth), 255, 0).astype(np.uint8),
        )
        depths.append(depth)
        images.append(rgb)
    rng = np.random.default_rng(seed + 1)
    xyz, tracks = _sparse_points(K, poses, depths, points_per_view, rng)
    colours = np.zeros((len(xyz), 3), dtype=np.uint8)
    for p, track in enumerate(tracks):
        v, xy = track[0]
        colours[p] = images[v][min(int(xy[1]), h - 1), min(int(xy[0]), w - 1)]
    _write_colmap(root / "sparse" / "0", K, poses, (w, h), names, xyz, tracks, colours)
    meta = {
        "generator": "priorbake.scene.synthetic",
        "version": SYNTHETIC_VERSION,
        "n_views": n_views,
        "size": [w, h],
        "seed": seed,
        "points_per_view": points_per_view,
        "world": "z up, ground z = 0",
        "ground_truth": {
            "depth": "depth_gt/<stem>.npy (H, W) float32 z-depth, NaN where no surface",
            "normal": (
                "normal_gt/<stem>.npy (H, W, 3) float32 OpenCV camera frame, facing the camera"
            ),
            "mask": "mask/<stem>.png 255 where a surface is seen",
        },
    }
    (root / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")
    return root
