"""Plane-sweep stereo: a weights-free multi-view depth prior with a confidence.

For every reference view the nearest views by pose are warped onto
fronto-parallel planes of the reference camera, sampled uniformly in inverse
depth. Each plane's photo-consistency is a windowed normalised
cross-correlation (NCC): the grey images are normalised once by their own
local mean and deviation, and the reference window is correlated with the
warped windows of the neighbours on one side of it pooled together (the NCC
of the window against the side's windows side by side); the better of the two
sides counts, so that neighbours that do not see a point (occlusion, out of
view) do not veto it. Per plane and neighbour that is one warp and two
multiply-adds, per side two window sums. The winning plane is refined by a
parabola through its neighbours on the cost curve, and the confidence says how
unambiguous the peak is: the peak NCC times its margin over the best plane
outside the peak, so textureless, repetitive or occluded pixels get a low
value.

The sweep is coarse to fine (``coarse_to_fine``, on by default). The coarse
level sweeps every plane on images area-downsampled to half the working size
(a quarter of the pixels, an NCC window of about half the side: 5 for 7), and
gives each pixel its winning plane and the best NCC outside that peak. The
fine level then sweeps, at every pixel of the working size with the full
window, only the ``band`` planes on either side of the coarse winner (3
planes by default): the homography of a fronto-parallel plane is affine in
its inverse depth, so each neighbour is resampled once per band offset with
a per-pixel map (cv2.remap). Its winner, parabola and peak NCC are full
resolution; the margin's second best is the coarse level's. Against the
single level (every plane at the working size, ``coarse_to_fine=False``) on
the demo scene this is about 2 x faster, with the demo targets met alike.

Depth comes out in scene units (the planes are placed with the scene's own
cameras), so the bake loop does not re-align it (``depth_kind = "scene"``).
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from priorbake.errors import InputError
from priorbake.geometry.cameras import camera_centers, pixel_offset, relative_pose, view_neighbours
from priorbake.geometry.resample import resize_map, scale_intrinsics
from priorbake.models.base import Batch, BatchResult, DepthKind, PriorModel, ViewPrediction
from priorbake.models.planesweep.cost import (
    _winner,
    band_winner,
    coarse_size,
    coarse_window,
    fill_holes,
    neighbour_groups,
    normalised_grey,
    peak_values,
    smooth_inverse_depth,
    sweep_volume,
)
from priorbake.scene.images import LoadedImage
from priorbake.scene.types import Scene, View

__all__ = [
    "FILL_HOLES_DEFAULT",
    "FILL_MAX_AREA",
    "FILL_RADIUS",
    "FILL_TOLERANCE",
    "PlaneSweepModel",
    "depth_range_from_cameras",
    "depth_range_from_points",
    "neighbour_groups",
    "plane_homographies",
    "stereo_neighbours",
]

# the smoothing takes every second pixel of its disc: a quarter of the work
# for the same spatial Gaussian
_SMOOTH_STEP = 2
# pixels the normalisation window is wider than the NCC window
_NORM_EXTRA = 8


def depth_range_from_points(
    points_depth: np.ndarray, *, margin: float = 0.15
) -> tuple[float, float] | None:
    """Sweep range from a view's sparse point depths: 0.5th and 99.5th percentiles, widened.

    Args:
        points_depth: (P,) z-depths of the sparse points the view observes.
        margin: relative widening (near / (1 + margin), far * (1 + margin)).
    Returns:
        (near, far) or None when fewer than 8 positive depths.
    """
    z = np.asarray(points_depth, dtype=np.float64).reshape(-1)
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) < 8:
        return None
    lo, hi = np.percentile(z, [0.5, 99.5])
    return float(lo / (1.0 + margin)), float(hi * (1.0 + margin))


def depth_range_from_cameras(
    cam_from_world: np.ndarray, index: int, tan_half_fov: float | None = None
) -> tuple[float, float]:
    """Sweep range from the cameras alone: the distance to the scene centre +- its extent.

    The scene centre is the point closest (least squares) to all optical axes,
    which suits cameras looking inwards at an object. The extent is 0.75 x the
    median camera distance to it; with ``tan_half_fov`` (of the narrower image
    axis) it is at most the radius of the largest sphere about the centre that
    every camera sees whole (distance x tan(half fov)), widened by 15 %: an
    object that the views frame, as in 360-degree captures, lies within it.
    Planes then go where the object is (3 x denser on lego than 0.75 x).

    Args:
        cam_from_world: (V, 3, 4) all cameras.
        index: the reference view.
        tan_half_fov: tangent of the half field of view, or None.
    Returns:
        (near, far) in scene units.
    """
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    centres = camera_centers(cam_from_world)
    axes = cam_from_world[:, 2, :3]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    # sum over cameras of (I - a a^T) (x - c) = 0
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    A = proj.sum(axis=0)
    b = np.einsum("vij,vj->i", proj, centres)
    if np.linalg.cond(A) < 1e8:
        target = np.linalg.solve(A, b)
    else:
        target = centres.mean(axis=0)
    dist = np.linalg.norm(centres - target, axis=1)
    share = 0.75 if tan_half_fov is None else min(0.75, 1.15 * float(tan_half_fov))
    extent = share * float(np.median(dist))
    z = float(cam_from_world[index, 2, :3] @ target + cam_from_world[index, 2, 3])
    z = max(z, float(dist[index]) * 0.25, 1e-6)
    return max(z - extent, 0.25 * z), z + extent


#: Hole filling (``fill_holes``): the support window's half width in pixels ...
FILL_RADIUS = 2
#: ... the largest NaN hole filled, in pixels of the working size ...
FILL_MAX_AREA = 16
#: ... the largest relative spread of the support's inverse depths (one surface) ...
FILL_TOLERANCE = 0.02
#: ... and whether the model fills by default (see the README's plane-sweep figures).
FILL_HOLES_DEFAULT = False


#: Beyond the nearest neighbours, a view is kept while the angle between its
#: optical axis and the reference's is at most this multiple of the nearest
#: neighbour's angle ...
STEREO_ANGLE_RATIO = 2.05
#: ... and at most this many degrees: a fronto-parallel window no longer
#: matches across wider angles, and such a neighbour only blurs the pooled cost ...
MAX_STEREO_ANGLE = 46.0
#: ... while views within this many degrees are always kept (forward-facing captures).
SMALL_STEREO_ANGLE = 10.0
#: Neighbours kept whatever their angle (the nearest by pose), when there are that many.
MIN_NEIGHBOURS = 2


def stereo_neighbours(cam_from_world: np.ndarray, k: int) -> list[list[int]]:
    """Up to ``k`` neighbours per view, nearest by pose, that make stereo pairs.

    The candidates come in :func:`~priorbake.geometry.cameras.view_neighbours`'
    order (centre distance and axis angle). The :data:`MIN_NEIGHBOURS` nearest
    are kept; a further one only when the angle between its optical axis and
    the reference's is within ``max(SMALL_STEREO_ANGLE, min(STEREO_ANGLE_RATIO
    x the nearest's angle, MAX_STEREO_ANGLE))``. A dense ring (the demo: 15
    degrees apart) keeps all ``k``; a 360-degree capture with few views
    (lego_mini: 17 views, neighbours 8 to 50 degrees apart) drops the far
    views, whose windows do not match.

    Args:
        cam_from_world: (V, 3, 4).
        k: neighbours wanted per view.
    Returns:
        per view, its neighbour indices, nearest first.
    """
    cams = np.asarray(cam_from_world, dtype=np.float64)
    candidates = view_neighbours(cams, max(2 * k, 8))
    axes = cams[:, 2, :3] / np.linalg.norm(cams[:, 2, :3], axis=1, keepdims=True)
    out = []
    for i, row in enumerate(candidates):
        row = [int(j) for j in row]
        angles = np.degrees(np.arccos(np.clip(axes[row] @ axes[i], -1.0, 1.0)))
        limit = max(
            SMALL_STEREO_ANGLE,
            min(STEREO_ANGLE_RATIO * float(angles[0]) if row else 0.0, MAX_STEREO_ANGLE),
        )
        kept = [j for m, j in enumerate(row) if m < MIN_NEIGHBOURS or angles[m] <= limit]
        out.append(kept[:k])
    return out


def plane_homographies(
    K_ref: np.ndarray,
    cam_from_world_ref: np.ndarray,
    K_src: np.ndarray,
    cam_from_world_src: np.ndarray,
    depths: np.ndarray,
) -> np.ndarray:
    """Homographies taking reference pixels to source pixels for fronto-parallel planes.

    The plane z = d of the reference camera induces
    ``H = K_src (R + t n^T / d) K_ref^-1`` with (R, t) the source-from-reference
    motion and n = (0, 0, 1). The result is expressed in OpenCV's integer
    pixel-centre coordinates (COLMAP coordinates minus 0.5), ready for
    ``cv2.warpPerspective(src, H, ..., WARP_INVERSE_MAP)``.

    Args:
        K_ref, K_src: (3, 3) intrinsics.
        cam_from_world_ref, cam_from_world_src: (3, 4).
        depths: (D,) plane depths in the reference camera.
    Returns:
        (D, 3, 3) float64.
    """
    R, t = relative_pose(cam_from_world_ref, cam_from_world_src)
    n = np.array([0.0, 0.0, 1.0])
    depths = np.asarray(depths, dtype=np.float64).reshape(-1)
    M = R[None] + (t[:, None] * n[None, :])[None] / depths[:, None, None]
    return pixel_offset(-0.5) @ K_src @ M @ np.linalg.inv(K_ref) @ pixel_offset(0.5)


def _grey(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    grey = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    if (grey.shape[1], grey.shape[0]) != size:
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    return grey


class PlaneSweepModel(PriorModel):
    """Plane-sweep stereo over the scene's own posed images (no weights).

    Args:
        num_planes: depth hypotheses, uniform in inverse depth.
        neighbours: source views per reference view, nearest by pose.
        resolution: largest image side to compute at (None: the view's size);
            the maps are resized back to the view's size.
        window: NCC window side in pixels (odd).
        depth_range: (near, far) for every view; None takes each view's range
            from its sparse points, or from the cameras when it has none.
        top_k: neighbours per side: the neighbours are split into the top_k
            on either side of the reference (along their baselines) and a
            plane's cost is the better side's pooled NCC (None: half of
            them, rounded up), so that neighbours behind an occluder drop out.
        smooth: radius in pixels of the confidence-weighted, depth-guided
            smoothing of the inverse depth (0: none); matching noise that
            normals from depth would amplify is averaged out, edges are kept.
        smooth_range: relative inverse-depth difference (sigma) beyond which
            the smoothing does not mix pixels.
        coarse_to_fine: sweep every plane on a half-resolution level first,
            then only the ``band`` planes either side of its winner at the
            working resolution (False: every plane at the working resolution,
            about 2 x slower; also used when the half level would be under
            16 pixels a side).
        band: planes on either side of the coarse winner the fine level
            evaluates at every pixel (1: the winner and its two neighbours,
            enough for the parabola).
        fill_holes: fill NaN holes of at most :data:`FILL_MAX_AREA` pixels
            whose support within :data:`FILL_RADIUS` pixels lies on one surface
            (inverse depths within :data:`FILL_TOLERANCE`), with a confidence
            no higher than the support's and at most half the view's largest
            (normalised: <= 0.5, never counted as confident); see
            :func:`~priorbake.models.planesweep.cost.fill_holes`.
    """

    name = "planesweep"
    kind = "multiview"
    depth_kind = DepthKind.SCENE
    has_confidence = True
    allows_nan = True

    def __init__(
        self,
        *,
        num_planes: int = 128,
        neighbours: int = 4,
        resolution: int | None = None,
        window: int = 7,
        depth_range: tuple[float, float] | None = None,
        top_k: int | None = None,
        smooth: int = 7,
        smooth_range: float = 0.08,
        coarse_to_fine: bool = True,
        band: int = 1,
        fill_holes: bool = FILL_HOLES_DEFAULT,
    ):
        if int(num_planes) < 3:
            raise InputError(f"--num-planes: need at least 3 planes, got {num_planes}")
        if int(neighbours) < 1:
            raise InputError(f"--neighbours: need at least 1 neighbour view, got {neighbours}")
        if int(window) < 3 or int(window) % 2 == 0:
            raise InputError(f"--window: the NCC window must be an odd number >= 3, got {window}")
        if resolution is not None and int(resolution) < 16:
            raise InputError(
                f"--resolution: the largest side must be at least 16 pixels, got {resolution}"
            )
        if depth_range is not None:
            near, far = (float(depth_range[0]), float(depth_range[1]))
            if not (0 < near < far and math.isfinite(far)):
                raise InputError(f"--depth-range: expected 0 < near < far, got {depth_range}")
            depth_range = (near, far)
        if top_k is not None and int(top_k) < 1:
            raise InputError(f"top_k: expected at least 1, got {top_k}")
        if int(smooth) < 0:
            raise InputError(f"smooth: expected a radius >= 0 pixels, got {smooth}")
        if int(band) < 1:
            raise InputError(f"band: expected at least 1 plane on either side, got {band}")
        if not float(smooth_range) > 0:
            raise InputError(
                f"smooth_range: expected a positive relative difference, got {smooth_range}"
            )
        self.num_planes = int(num_planes)
        self.neighbours = int(neighbours)
        self.resolution = None if resolution is None else int(resolution)
        self.window = int(window)
        self.depth_range = depth_range
        self.top_k = None if top_k is None else int(top_k)
        self.smooth = int(smooth)
        self.smooth_range = float(smooth_range)
        self.coarse_to_fine = bool(coarse_to_fine)
        self.band = int(band)
        self.fill_holes = bool(fill_holes)

    # ------------------------------------------------------------------ contract

    def attrs(self) -> dict:
        return {
            "model": "planesweep",
            "weights": None,
            "runtime": {"numpy": np.__version__, "opencv": cv2.__version__},
            "preprocess": {
                "grey": "ITU-R 601 luma of RGB in [0, 1], alpha composited on white",
                "resize": "area" if self.resolution is not None else "none",
            },
            "options": self.options(),
            "outputs": {
                "depth": "z-depth in scene units, NaN where no plane correlates",
                "confidence": "peak NCC x peak margin, in [0, 1]",
            },
        }

    def options(self) -> dict:
        return {
            "num_planes": self.num_planes,
            "neighbours": self.neighbours,
            "neighbour_choice": (
                f"nearest by pose; beyond the {MIN_NEIGHBOURS} nearest, only views whose optical "
                f"axis is within max({SMALL_STEREO_ANGLE:g}, min({STEREO_ANGLE_RATIO:g} x the "
                f"nearest's angle, {MAX_STEREO_ANGLE:g})) degrees"
            ),
            "depth_range_without_points": "the sphere every camera sees about the axes' meeting point, +15 %",
            "resolution": self.resolution,
            "window": self.window,
            "depth_range": None if self.depth_range is None else list(self.depth_range),
            "top_k": self.top_k,
            "smooth": self.smooth,
            "smooth_range": self.smooth_range,
            "sampling": "uniform in inverse depth",
            "cost": "windowed NCC of locally normalised images, pooled over the top_k neighbours of either side, the better side",
            "normalisation_window": self.window + _NORM_EXTRA,
            "refinement": "parabola in inverse depth, then confidence-weighted depth-guided smoothing",
            "confidence": "peak NCC x margin over the best plane outside the peak",
            "coarse_to_fine": self.coarse_to_fine,
            "band": self.band,
            "fill_holes": self.fill_holes,
            "hole_filling": (
                f"NaN holes of <= {FILL_MAX_AREA} pixels off the border whose valid pixels within "
                f"{FILL_RADIUS} pixels agree within {FILL_TOLERANCE:g} relative inverse depth: "
                "their confidence-weighted mean; confidence min(their least, half the view's "
                "largest), so filled pixels normalise to <= 0.5"
                if self.fill_holes
                else "none"
            ),
            "levels": (
                "coarse: all planes at half the working size (area downsampled, NCC window "
                f"{coarse_window(self.window)}, normalisation window {(self.window + _NORM_EXTRA) // 2}); "
                f"fine: the {2 * self.band + 1} planes around the coarse winner per pixel at the "
                "working size (full window), its winner refined by the parabola; the margin's "
                "second-best plane comes from the coarse level"
                if self.coarse_to_fine
                else "single: all planes at the working size"
            ),
        }

    def plan(self, scene: Scene) -> list[Batch]:
        n_views = len(scene.views)
        if n_views < 2:
            raise InputError(
                f"{scene.root}: plane sweep needs at least 2 posed views, the scene has {n_views}"
            )
        poses = np.stack([v.cam_from_world for v in scene.views])
        nbrs = stereo_neighbours(poses, self.neighbours)
        return [Batch(run=[i] + nbrs[i], write=[i]) for i in range(n_views)]

    def run(self, scene: Scene, batch: Batch, images: dict[int, LoadedImage]) -> BatchResult:
        predictions: dict[int, ViewPrediction] = {}
        started = time.perf_counter()
        for ref in batch.write:
            sources = [j for j in batch.run if j != ref]
            if not sources:
                raise InputError(
                    f"{scene.views[ref].name}: plane sweep needs at least one neighbour view"
                )
            depth, conf = self.sweep(scene, ref, sources, images)
            predictions[ref] = ViewPrediction(depth_model=depth, confidence_raw=conf)
        return BatchResult(predictions=predictions, seconds_in_model=time.perf_counter() - started)

    # ------------------------------------------------------------------ the sweep

    def _work_size(self, view: View) -> tuple[int, int]:
        w, h = view.size
        if self.resolution is None or max(w, h) <= self.resolution:
            return (w, h)
        s = self.resolution / max(w, h)
        return (max(8, round(w * s)), max(8, round(h * s)))

    def view_depth_range(self, scene: Scene, index: int) -> tuple[float, float]:
        """(near, far) swept for one view: the option, else sparse points, else cameras."""
        if self.depth_range is not None:
            return self.depth_range
        view = scene.views[index]
        if view.points_depth is not None:
            rng = depth_range_from_points(view.points_depth)
            if rng is not None:
                return rng
        poses = np.stack([v.cam_from_world for v in scene.views])
        w, h = view.size
        tan_half = min(0.5 * w / view.K[0, 0], 0.5 * h / view.K[1, 1])
        return depth_range_from_cameras(poses, index, tan_half)

    def sweep(
        self, scene: Scene, ref: int, sources: list[int], images: dict[int, LoadedImage]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth and raw confidence of one reference view.

        Args:
            scene: the scene (cameras).
            ref: reference view index.
            sources: neighbour view indices.
            images: decoded images of ``ref`` and every source.
        Returns:
            depth (H, W) float32 in scene units, NaN where no plane correlates;
            confidence (H, W) float32 in [0, 1]; both at the reference view's size.
        """
        view = scene.views[ref]
        size = self._work_size(view)
        w, h = size
        for i in [ref, *sources]:
            got = images[i].rgb.shape
            want = scene.views[i].size
            if got[:2] != (want[1], want[0]):
                raise InputError(
                    f"{scene.views[i].name}: image is {got[1]}x{got[0]} but the camera says {want[0]}x{want[1]}"
                )
        near, far = self.view_depth_range(scene, ref)
        inv_depths = np.linspace(1.0 / near, 1.0 / far, self.num_planes)
        K_ref = scale_intrinsics(view.K, view.size, size)

        # each image is normalised over a window wider than the NCC's (see
        # normalised_grey): measured on the demo scene, +8 pixels balances the
        # confident fraction (wider: more) against its accuracy (wider: less)
        norm_win = (self.window + _NORM_EXTRA, self.window + _NORM_EXTRA)
        ref_grey = _grey(images[ref].rgb, size)
        ref_norm = normalised_grey(ref_grey, norm_win)
        src, greys, poses, centres = [], [], [], []
        for j in sources:
            g = _grey(images[j].rgb, self._work_size(scene.views[j]))
            K_src = scale_intrinsics(
                scene.views[j].K, scene.views[j].size, (g.shape[1], g.shape[0])
            )
            homographies = plane_homographies(
                K_ref, view.cam_from_world, K_src, scene.views[j].cam_from_world, 1.0 / inv_depths
            )
            src.append((normalised_grey(g, norm_win), homographies))
            greys.append(g)
            poses.append(scene.views[j].cam_from_world)
            centres.append(camera_centers(scene.views[j].cam_from_world[None])[0])
        top_k = min(self.top_k if self.top_k is not None else (len(src) + 1) // 2, len(src))
        groups = neighbour_groups(view.cam_from_world, np.array(centres), top_k)
        coarse = coarse_size(size) if self.coarse_to_fine else None
        if coarse is None:
            volume, best, scale = sweep_volume(ref_norm, src, groups, self.window)
            inv, conf = _winner(volume, inv_depths, best=best, scale=scale)
        else:
            # the coarse level: every plane on a quarter of the pixels, area
            # downsampled images, NCC and normalisation windows about halved
            K_c = scale_intrinsics(view.K, view.size, coarse)
            win_c = coarse_window(self.window)
            norm_c = ((self.window + _NORM_EXTRA) // 2,) * 2
            ref_c = normalised_grey(
                cv2.resize(ref_grey, coarse, interpolation=cv2.INTER_AREA), norm_c
            )
            src_c = []
            for j, g, pose in zip(sources, greys, poses, strict=True):
                g_size = (g.shape[1], g.shape[0])
                g_c_size = (max(8, round(g_size[0] / 2)), max(8, round(g_size[1] / 2)))
                g_c = cv2.resize(g, g_c_size, interpolation=cv2.INTER_AREA)
                K_src_c = scale_intrinsics(scene.views[j].K, scene.views[j].size, g_c_size)
                H_c = plane_homographies(K_c, view.cam_from_world, K_src_c, pose, 1.0 / inv_depths)
                src_c.append((normalised_grey(g_c, norm_c), H_c))
            volume_c, best_c, scale_c = sweep_volume(ref_c, src_c, groups, win_c)
            _, c2_c = peak_values(volume_c, best_c, scale_c)
            del volume_c
            # the fine level: the band of planes around the coarse winner, at
            # every pixel of the working size
            centre = cv2.resize(best_c.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
            c2 = cv2.resize(c2_c, size, interpolation=cv2.INTER_NEAREST)
            inv, conf = band_winner(
                ref_norm,
                src,
                groups,
                self.window,
                inv_depths,
                centre.astype(np.int32),
                c2,
                self.band,
            )
        if self.smooth > 0:
            inv = smooth_inverse_depth(
                inv, conf, self.smooth, relative=self.smooth_range, step=_SMOOTH_STEP
            )
        if self.fill_holes:
            inv, conf, _ = fill_holes(
                inv, conf, radius=FILL_RADIUS, max_area=FILL_MAX_AREA, tolerance=FILL_TOLERANCE
            )
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(inv > 0, 1.0 / inv, np.nan).astype(np.float32)
        if size != view.size:
            depth = resize_map(depth, view.size, "linear").astype(np.float32)
            conf = resize_map(conf, view.size, "linear").astype(np.float32)
            conf = np.nan_to_num(conf, nan=0.0)
        return depth, conf
