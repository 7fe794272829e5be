"""A deterministic synthetic scene with exact ground truth, for the demo and the tests.

The scene is a textured ground square with a sphere, a box, a cylinder and a
small sphere on it, seen by a ring of cameras looking at the centre. Images are
ray cast analytically in numpy (nearest hit of ray-plane, ray-sphere, ray-box
and ray-cylinder intersections). Albedo is solid 3-D value noise of the world
point, so every view sees the same texture at the same surface point; the
octaves finer than about two pixels are faded out per pixel (from the pixel's
footprint on the surface) so that one ray per pixel does not alias. Shading is
a mild view-independent Lambertian term, so the images are photo-consistent.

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
from pathlib import Path

import cv2
import numpy as np

from priorbake.geometry.cameras import look_at

__all__ = [
    "SYNTHETIC_VERSION",
    "generate_scene",
    "ring_cameras",
    "render_view",
]

SYNTHETIC_VERSION = 1

_GROUND_HALF = 2.8
_TARGET = np.array([0.0, 0.0, 0.35])
_LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])

# (kind, parameters, base colour RGB, texture offset)
_SPHERES = [
    (np.array([-0.75, -0.45, 0.5]), 0.5, (0.95, 0.55, 0.35), 11.0),
    (np.array([-0.15, -1.35, 0.25]), 0.25, (0.45, 0.85, 0.55), 23.0),
]
_BOX = (
    np.array([0.8, -0.3, 0.4]),
    np.array([0.38, 0.3, 0.4]),
    math.radians(30.0),
    (0.4, 0.6, 0.95),
    37.0,
)
_CYLINDER = (np.array([0.15, 0.9]), 0.38, (0.0, 1.0), (0.9, 0.85, 0.4), 53.0)
_GROUND_COLOUR = (0.85, 0.8, 0.75)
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


def _intersect(origin: np.ndarray, dirs: np.ndarray):
    """Nearest hit of rays origin + t dirs; returns t (N,), normal (N,3), colour (N,3), offset (N,)."""
    n = len(dirs)
    t_best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    colour = np.zeros((n, 3))
    offset = np.zeros(n)

    def take(t: np.ndarray, nrm: np.ndarray, col, off: float) -> None:
        better = t < t_best
        t_best[better] = t[better]
        normal[better] = nrm[better] if nrm.ndim == 2 else nrm
        colour[better] = col
        offset[better] = off

    eps = 1e-6
    # ground square z = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[2] / dirs[:, 2]
    p = origin + t[:, None] * dirs
    ok = (
        (dirs[:, 2] < 0)
        & (t > eps)
        & (np.abs(p[:, 0]) <= _GROUND_HALF)
        & (np.abs(p[:, 1]) <= _GROUND_HALF)
    )
    take(np.where(ok, t, np.inf), np.array([0.0, 0.0, 1.0]), _GROUND_COLOUR, 0.0)

    a = np.einsum("ij,ij->i", dirs, dirs)
    for centre, radius, col, off in _SPHERES:
        oc = origin - centre
        b = 2.0 * dirs @ oc
        c = oc @ oc - radius * radius
        disc = b * b - 4.0 * a * c
        ok = disc > 0
        t = np.where(ok, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), np.inf)
        t = np.where(t > eps, t, np.inf)
        nrm = (origin + t[:, None] * dirs - centre) / radius
        take(t, np.nan_to_num(nrm), col, off)

    # box rotated about z: slab test in its own frame
    centre, half, yaw, col, off = _BOX
    cz, sz = math.cos(yaw), math.sin(yaw)
    box_from_world = np.array([[cz, sz, 0.0], [-sz, cz, 0.0], [0.0, 0.0, 1.0]])
    o_local = box_from_world @ (origin - centre)
    d_local = dirs @ box_from_world.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_local
        t0 = (-half - o_local) * inv
        t1 = (half - o_local) * inv
    t_near = np.minimum(t0, t1)
    t_far = np.maximum(t0, t1)
    t_enter = t_near.max(axis=1)
    axis = t_near.argmax(axis=1)
    t_exit = t_far.min(axis=1)
    ok = (t_enter <= t_exit) & (t_enter > eps)
    nrm_local = np.zeros((n, 3))
    nrm_local[np.arange(n), axis] = -np.sign(d_local[np.arange(n), axis])
    take(np.where(ok, t_enter, np.inf), nrm_local @ box_from_world, col, off)

    # vertical cylinder with a top cap
    axis_xy, radius, (z0, z1), col, off = _CYLINDER
    oxy = origin[:2] - axis_xy
    dxy = dirs[:, :2]
    a2 = np.einsum("ij,ij->i", dxy, dxy)
    b2 = 2.0 * dxy @ oxy
    c2 = oxy @ oxy - radius * radius
    disc = b2 * b2 - 4.0 * a2 * c2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b2 - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a2)
    z = origin[2] + t * dirs[:, 2]
    ok = (disc > 0) & (a2 > 1e-12) & (t > eps) & (z >= z0) & (z <= z1)
    p = origin + np.where(ok, t, 0.0)[:, None] * dirs
    nrm = np.zeros((n, 3))
    nrm[:, :2] = (p[:, :2] - axis_xy) / radius
    take(np.where(ok, t, np.inf), nrm, col, off)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z1 - origin[2]) / dirs[:, 2]
    p = origin + np.nan_to_num(t)[:, None] * dirs
    ok = (t > eps) & (np.sum((p[:, :2] - axis_xy) ** 2, axis=1) <= radius * radius)
    take(np.where(ok, t, np.inf), np.array([0.0, 0.0, 1.0]), col, off)
    return t_best, normal, colour, offset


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
            f"render_view: expected K (3, 3) and cam_from_world (3, 4), got {K.shape} and {cam_from_world.shape}"
        )
    R = cam_from_world[:, :3]
    centre = -R.T @ cam_from_world[:, 3]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(w * h)], axis=1)
    rays_cam = pix @ np.linalg.inv(K).T  # z = 1, so the ray parameter is the z-depth
    dirs = rays_cam @ R  # rows: R^T d
    t, normal_world, colour, offset = _intersect(centre, dirs)
    hit = np.isfinite(t)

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
    n_cam = normal_world @ R.T
    facing = np.einsum("ij,ij->i", n_cam, rays_cam) > 0
    n_cam[facing] *= -1.0
    n_cam[~hit] = np.nan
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
        t_hit, _, _, _ = _intersect(centre, xyz[idx] - centre)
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
    for track in tracks:
        el = []
        for v, xy in track:
            el.append((v, len(per_image[v])))
            per_image[v].append(xy)
        elements.append(el)
    for v, name in enumerate(names):
        image = pycolmap.Image(name=name, camera_id=1, image_id=v + 1)
        image.points2D = [pycolmap.Point2D(np.asarray(xy, dtype=np.float64)) for xy in per_image[v]]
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
            "normal": "normal_gt/<stem>.npy (H, W, 3) float32 OpenCV camera frame, facing the camera",
            "mask": "mask/<stem>.png 255 where a surface is seen",
        },
    }
    (root / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")
    return root
