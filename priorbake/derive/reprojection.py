"""Reprojection consistency: how well posed views' depth maps agree, as pure array functions.

A monocular prior (Depth-Anything, StableNormal, ...) carries no confidence,
which is why it hurts reconstruction where it is wrong. Once its depth is
aligned to scene units, the scene's other posed views can vouch for it: every
pixel of a reference view is back-projected with its depth, projected into the
nearest views, and compared with the depth those views predict there.

The score (per reference pixel p, over its neighbour views n):

    z_n(p)   z of p's 3D point in n's camera frame
    d_n(p)   n's own depth sampled where p lands (cv2.remap, NaN-aware)
    r_n(p) = (z_n - d_n) / d_n                   relative depth error
    evidence   z_n > 0, d_n finite, and r_n <= occlusion
    agree_n  = exp(-(r_n / tau)^2)  [x exp(-(angle_n / tau_normal)^2) with normals]
    raw(p)   = sum_n agree_n / #evidence          (0 where no neighbour has evidence)

``r_n > occlusion`` means n sees a surface in front of p: p may simply be
hidden in n, so n gives no evidence instead of a disagreement. ``r_n < 0``
beyond tau (p floats in front of what n sees, in n's free space) is a
disagreement. A pixel no neighbour can check scores 0: the prior is not
confirmed there. ``raw`` is in [0, 1]; the confidence stored beside it is its
per-view min-max normalisation (as VGGT's is), over the pixels with valid
depth.

Bilinear sampling returns NaN when any of its four taps is NaN or outside the
neighbour image, so samples never mix a surface with the background across a
silhouette; ``interpolation="nearest"`` keeps one more pixel at silhouettes.

Layers: :func:`project_depth`, :func:`warp_depth` and :func:`consistency_score`
work on arrays of one reference view and its neighbours;
:func:`consistency_confidence` works on in-memory (or lazily loaded) lists of
views. :mod:`priorbake.derive.consistency` runs them over a cache.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from priorbake.checks import Dims, as_K, check_array, check_shape, expected
from priorbake.errors import InputError
from priorbake.geometry.cameras import pixel_offset, relative_pose
from priorbake.geometry.confidence import normalize_confidence

__all__ = [
    "consistency_confidence",
    "consistency_score",
    "project_depth",
    "warp_depth",
]

_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}
_NAN = float("nan")


# -- checks ---------------------------------------------------------------------


def _camera(name: str, K, cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    K = as_K(K, f"{name} K")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise expected(f"{name} K", "a pinhole matrix with last row (0, 0, 1)", K[2].tolist())
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    check_shape(f"{name} cam_from_world", cam_from_world, "3 4")
    return K, cam_from_world


def _interp_flag(interpolation: str) -> int:
    try:
        return _INTERPOLATION[interpolation]
    except KeyError:
        raise InputError(
            f"interpolation: expected one of {sorted(_INTERPOLATION)}, got {interpolation!r}"
        ) from None


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    """float32 depth with non-positive values set to NaN (copy only when needed)."""
    depth = np.asarray(depth, dtype=np.float32)
    bad = depth <= 0
    if bad.any():
        depth = depth.copy()
        depth[bad] = np.nan
    return depth


def _pad_for(flag: int, image: np.ndarray) -> tuple[np.ndarray, int]:
    """The neighbour map as cv2.remap should see it, and the padding added.

    Bilinear taps reach one pixel past a sample, so samples in the last half
    pixel of the image would hit the NaN border; a one-pixel replicated border
    keeps them (and only them: a tap one pixel further out is NaN again).
    """
    if flag == cv2.INTER_NEAREST:
        return image, 0
    return cv2.copyMakeBorder(image, 1, 1, 1, 1, cv2.BORDER_REPLICATE), 1


# -- the warp -------------------------------------------------------------------


def _relative_homography(ref_K, ref_cam_from_world, nbr_K, nbr_cam_from_world, pad=0):
    """(G (3,3), q (3,), R_rel) with ``h = depth * G @ (j, i, 1) + q`` for pixel (row i, col j).

    h = (x', y', z) where z is the point's depth in the neighbour and
    (x'/z, y'/z) its position in cv2.remap's index convention in the neighbour
    image padded by ``pad`` pixels (the +0.5 pixel centres of both views and
    the padding are folded into G and q, so the per-pixel work is a few
    multiply-adds).
    """
    R_rel, t_rel = relative_pose(ref_cam_from_world, nbr_cam_from_world)
    to_index = pixel_offset(pad - 0.5)
    from_index = pixel_offset(0.5)
    G = to_index @ nbr_K @ R_rel @ np.linalg.inv(ref_K) @ from_index
    q = to_index @ nbr_K @ t_rel
    return G, q, R_rel


class _Workspace:
    """Reusable float32 buffers for one reference size, so a pair allocates nothing big."""

    def __init__(self, height: int, width: int):
        self.shape = (height, width)
        self.rows = np.arange(height, dtype=np.float64)[:, None]
        self.cols = np.arange(width, dtype=np.float64)[None, :]
        self.map_x = np.empty(self.shape, np.float32)
        self.map_y = np.empty(self.shape, np.float32)
        self.z = np.empty(self.shape, np.float32)
        self.tmp = np.empty(self.shape, np.float32)
        self.ev = np.empty(self.shape, bool)
        self.ev2 = np.empty(self.shape, bool)


def _remap_coords(depth: np.ndarray, G: np.ndarray, q: np.ndarray, ws: _Workspace) -> None:
    """Fill ws.map_x, ws.map_y (remap index coords) and ws.z from a float32 depth."""
    for out, c in ((ws.map_x, 0), (ws.map_y, 1), (ws.z, 2)):
        row = (G[c, 1] * ws.rows + G[c, 2]).astype(np.float32)
        col = (G[c, 0] * ws.cols).astype(np.float32)
        np.add(row, col, out=out)
        np.multiply(out, depth, out=out)
        out += np.float32(q[c])
    np.divide(1.0, ws.z, out=ws.tmp)
    ws.map_x *= ws.tmp
    ws.map_y *= ws.tmp


def project_depth(
    ref_depth: npt.ArrayLike,
    ref_K: npt.ArrayLike,
    ref_cam_from_world: npt.ArrayLike,
    nbr_K: npt.ArrayLike,
    nbr_cam_from_world: npt.ArrayLike,
) -> tuple[np.ndarray, np.ndarray]:
    """Where each reference pixel's 3D point lands in a neighbour view.

    Args:
        ref_depth: (H, W) float z-depth of the reference view (NaN invalid).
        ref_K, nbr_K: (3, 3) pinhole intrinsics (pixel centres at +0.5).
        ref_cam_from_world, nbr_cam_from_world: (3, 4) [R|t], OpenCV axes.
    Returns:
        xy: (H, W, 2) float32 pixel coordinates in the neighbour, +0.5 convention.
        z: (H, W) float32 depth of the point in the neighbour's camera frame.
    """
    depth = _clean_depth(check_array("ref_depth", ref_depth, "H W", "floating"))
    ref_K, ref_cam_from_world = _camera("reference", ref_K, ref_cam_from_world)
    nbr_K, nbr_cam_from_world = _camera("neighbour", nbr_K, nbr_cam_from_world)
    G, q, _ = _relative_homography(ref_K, ref_cam_from_world, nbr_K, nbr_cam_from_world)
    ws = _Workspace(*depth.shape)
    _remap_coords(depth, G, q, ws)
    xy = np.stack([ws.map_x + np.float32(0.5), ws.map_y + np.float32(0.5)], axis=-1)
    return xy, ws.z.copy()


def warp_depth(
    ref_depth: npt.ArrayLike,
    ref_K: npt.ArrayLike,
    ref_cam_from_world: npt.ArrayLike,
    nbr_depth: npt.ArrayLike,
    nbr_K: npt.ArrayLike,
    nbr_cam_from_world: npt.ArrayLike,
    *,
    interpolation: str = "linear",
) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour's depth gathered at each reference pixel's projection.

    Args:
        ref_depth: (H, W) float reference z-depth (NaN invalid).
        nbr_depth: (H', W') float neighbour z-depth (NaN invalid).
        ref_K, nbr_K: (3, 3); ref_cam_from_world, nbr_cam_from_world: (3, 4).
        interpolation: "linear" (NaN if any tap is NaN or outside) or "nearest".
    Returns:
        z: (H, W) float32 depth of the reference points in the neighbour frame.
        sampled: (H, W) float32 neighbour depth there (NaN outside its image).
    """
    flag = _interp_flag(interpolation)
    depth = _clean_depth(check_array("ref_depth", ref_depth, "H W", "floating"))
    nbr = _clean_depth(check_array("nbr_depth", nbr_depth, "H W", "floating"))
    ref_K, ref_cam_from_world = _camera("reference", ref_K, ref_cam_from_world)
    nbr_K, nbr_cam_from_world = _camera("neighbour", nbr_K, nbr_cam_from_world)
    nbr, pad = _pad_for(flag, nbr)
    G, q, _ = _relative_homography(ref_K, ref_cam_from_world, nbr_K, nbr_cam_from_world, pad)
    ws = _Workspace(*depth.shape)
    _remap_coords(depth, G, q, ws)
    sampled = cv2.remap(
        nbr, ws.map_x, ws.map_y, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN
    )
    return ws.z.copy(), sampled


# -- the score ------------------------------------------------------------------


def _pair_agreement(
    depth,
    ref_normal,
    nbr_depth,
    nbr_normal,
    G,
    q,
    R_rel,
    ws,
    acc,
    count,
    *,
    flag,
    tau,
    occlusion,
    tau_normal,
) -> None:
    """Add one neighbour's agreement into ``acc`` and its evidence into ``count``."""
    _remap_coords(depth, G, q, ws)
    sampled = cv2.remap(
        nbr_depth, ws.map_x, ws.map_y, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=_NAN
    )
    rel = ws.tmp
    np.subtract(ws.z, sampled, out=rel)
    rel /= sampled
    # NaN compares False, so invalid samples drop out of the evidence here.
    np.less_equal(rel, np.float32(occlusion), out=ws.ev)
    np.greater(ws.z, 0.0, out=ws.ev2)
    ws.ev &= ws.ev2
    np.square(rel, out=rel)
    rel *= np.float32(-1.0 / (tau * tau))
    np.exp(rel, out=rel)
    if ref_normal is not None:
        rel *= _normal_agreement(ref_normal, nbr_normal, R_rel, ws, flag, tau_normal)
    np.logical_not(ws.ev, out=ws.ev2)
    np.copyto(rel, 0.0, where=ws.ev2)
    acc += rel
    count += ws.ev


def _normal_agreement(ref_normal, nbr_normal, R_rel, ws, flag, tau_normal) -> np.ndarray:
    """exp(-(angle / tau_normal)^2) between the rotated reference normal and the sampled one."""
    sampled = cv2.remap(
        nbr_normal,
        ws.map_x,
        ws.map_y,
        flag,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(_NAN,) * 3,
    )
    rotated = ref_normal @ R_rel.T.astype(np.float32)
    dot = np.einsum("hwc,hwc->hw", rotated, sampled)
    norm = np.linalg.norm(sampled, axis=-1) * np.linalg.norm(rotated, axis=-1)
    cos = np.clip(dot / norm, -1.0, 1.0)
    angle = np.arccos(cos)
    out = np.exp(-np.square(angle / tau_normal)).astype(np.float32)
    out[~np.isfinite(out)] = 0.0
    return out


def consistency_score(
    ref_depth: npt.ArrayLike,
    ref_K: npt.ArrayLike,
    ref_cam_from_world: npt.ArrayLike,
    nbr_depths: Sequence[np.ndarray],
    nbr_Ks: npt.ArrayLike,
    nbr_cams_from_world: npt.ArrayLike,
    *,
    ref_normal: npt.ArrayLike | None = None,
    nbr_normals: Sequence[np.ndarray] | None = None,
    tau: float = 0.01,
    occlusion: float | None = None,
    tau_normal_deg: float = 10.0,
    interpolation: str = "linear",
) -> np.ndarray:
    """The raw consistency score of one reference view against its neighbours.

    Args:
        ref_depth: (H, W) float z-depth in scene units (NaN invalid).
        ref_K: (3, 3); ref_cam_from_world: (3, 4).
        nbr_depths: k arrays (H_n, W_n) float, the neighbours' depths.
        nbr_Ks: (k, 3, 3); nbr_cams_from_world: (k, 3, 4).
        ref_normal: (H, W, 3) float camera-frame normals, with ``nbr_normals``
            (k arrays (H_n, W_n, 3)) to multiply in the normal agreement.
        tau: relative depth error at which agreement falls to exp(-1).
        occlusion: relative error beyond which the neighbour is taken to see an
            occluder in front (no evidence); default 3 * tau.
        tau_normal_deg: angle (degrees) at which normal agreement falls to exp(-1).
        interpolation: "linear" or "nearest" sampling of the neighbours.
    Returns:
        (H, W) float32 raw score in [0, 1]; NaN where ``ref_depth`` is invalid,
        0 where no neighbour has evidence.
    """
    flag = _interp_flag(interpolation)
    ref_dims: Dims = {}
    depth = _clean_depth(check_array("ref_depth", ref_depth, "H W", "floating", ref_dims))
    ref_K, ref_cam_from_world = _camera("reference", ref_K, ref_cam_from_world)
    if not tau > 0:
        raise InputError(f"tau: expected a positive relative depth error, got {tau}")
    occlusion = 3.0 * tau if occlusion is None else float(occlusion)
    if not occlusion > 0:
        raise InputError(f"occlusion: expected a positive relative depth error, got {occlusion}")
    nbr_Ks = np.asarray(nbr_Ks, dtype=np.float64).reshape(-1, 3, 3)
    nbr_cams_from_world = np.asarray(nbr_cams_from_world, dtype=np.float64).reshape(-1, 3, 4)
    k = len(nbr_depths)
    if nbr_Ks.shape[0] != k or nbr_cams_from_world.shape[0] != k:
        raise expected(
            "neighbours",
            f"{k} K and cam_from_world matrices for {k} depth maps",
            f"{nbr_Ks.shape[0]} and {nbr_cams_from_world.shape[0]}",
        )
    use_normals = ref_normal is not None
    if use_normals:
        ref_normal = np.asarray(ref_normal, dtype=np.float32)
        check_shape("ref_normal", ref_normal, "H W 3", ref_dims)
        if nbr_normals is None or len(nbr_normals) != k:
            got = None if nbr_normals is None else len(nbr_normals)
            raise expected("nbr_normals", f"{k} normal maps with ref_normal", got)
    tau_normal = np.deg2rad(float(tau_normal_deg))
    ws = _Workspace(*depth.shape)
    acc = np.zeros(depth.shape, np.float32)
    count = np.zeros(depth.shape, np.float32)
    for n in range(k):
        nbr_dims: Dims = {}
        nbr_depth = _clean_depth(
            check_array(f"nbr_depths[{n}]", nbr_depths[n], "H W", "floating", nbr_dims)
        )
        nbr_K, nbr_cfw = _camera(f"neighbour {n}", nbr_Ks[n], nbr_cams_from_world[n])
        nbr_normal = None
        if use_normals and nbr_normals is not None:
            nbr_normal = np.asarray(nbr_normals[n], dtype=np.float32)
            check_shape(f"nbr_normals[{n}]", nbr_normal, "H W 3", nbr_dims)
        nbr_depth, pad = _pad_for(flag, nbr_depth)
        if nbr_normal is not None:
            nbr_normal, _ = _pad_for(flag, nbr_normal)
        G, q, R_rel = _relative_homography(ref_K, ref_cam_from_world, nbr_K, nbr_cfw, pad)
        _pair_agreement(
            depth,
            ref_normal,
            nbr_depth,
            nbr_normal,
            G,
            q,
            R_rel,
            ws,
            acc,
            count,
            flag=flag,
            tau=tau,
            occlusion=occlusion,
            tau_normal=tau_normal,
        )
    np.maximum(count, 1.0, out=count)
    acc /= count
    acc[np.isnan(depth)] = np.nan
    return acc


def _normalise(raw: np.ndarray) -> np.ndarray:
    valid = np.isfinite(raw)
    if not valid.any() or not np.nanmax(raw) > 0:
        # Nothing confirmed anywhere: min-max would turn a constant 0 into 1.
        return np.zeros(raw.shape, np.float32)
    return normalize_confidence(raw, valid)


def consistency_confidence(
    ref_index: int,
    depths: Sequence[np.ndarray] | Mapping[int, np.ndarray],
    Ks: npt.ArrayLike,
    cam_from_world: npt.ArrayLike,
    neighbours: npt.ArrayLike,
    *,
    normals: Sequence[np.ndarray] | Mapping[int, np.ndarray] | None = None,
    tau: float = 0.01,
    occlusion: float | None = None,
    tau_normal_deg: float = 10.0,
    interpolation: str = "linear",
) -> tuple[np.ndarray, np.ndarray]:
    """Consistency confidence of view ``ref_index`` from its neighbour views.

    Args:
        ref_index: the reference view.
        depths: per-view (H_v, W_v) float depth in scene units, indexable by view
            (a list, or any mapping that loads views lazily).
        Ks: (V, 3, 3); cam_from_world: (V, 3, 4).
        neighbours: (k,) neighbour indices of ``ref_index``, or (V, k) for all views
            (as :func:`priorbake.geometry.view_neighbours` returns).
        normals: per-view (H_v, W_v, 3) normals, to add the normal agreement.
        tau, occlusion, tau_normal_deg, interpolation: see :func:`consistency_score`.
    Returns:
        confidence: (H, W) float32 in [0, 1], min-max normalised over valid depth.
        raw: (H, W) float32 raw score (see the module docstring).
    """
    Ks = np.asarray(Ks, dtype=np.float64)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    dims = check_shape("Ks", Ks, "V 3 3")
    check_shape("cam_from_world", cam_from_world, "V 3 4", dims)
    table = np.asarray(neighbours, dtype=np.int64)
    check_shape("neighbours", table, "k | V k")
    row = table[ref_index] if table.ndim == 2 else table
    nbrs = [int(n) for n in row if int(n) != ref_index]
    raw = consistency_score(
        depths[ref_index],
        Ks[ref_index],
        cam_from_world[ref_index],
        [depths[n] for n in nbrs],
        Ks[nbrs],
        cam_from_world[nbrs],
        ref_normal=None if normals is None else normals[ref_index],
        nbr_normals=None if normals is None else [normals[n] for n in nbrs],
        tau=tau,
        occlusion=occlusion,
        tau_normal_deg=tau_normal_deg,
        interpolation=interpolation,
    )
    return _normalise(raw), raw
