"""Reading a cache: what trainers call.

    cache = priorbake.open_cache("cache/dtu/scan24.zarr")
    view = cache.prior("vggt")["0000.png"]      # or [0]
    view.depth, view.normal, view.confidence, view.K, view.cam_from_world, view.size

Maps come back at the view's own size (the NaN padding stripped), as float32
numpy arrays; a map the prior does not have is None.
"""

from __future__ import annotations

import mmap
import os
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from pathlib import Path

import numpy as np

from priorbake.cache import remote
from priorbake.cache.integrity import camera_problems, damaged_views
from priorbake.cache.lock import lock_holder
from priorbake.cache.store import (
    _MAP_POPULATE,
    ChunkReader,
    open_group,
    read_flags,
    read_scalars,
)
from priorbake.cache.versions import NeedsMigration, read_element
from priorbake.errors import InputError

__all__ = ["READ_THREADS", "Cache", "Prior", "PriorView", "open_cache"]

_MAPS = ("depth", "depth_model", "confidence", "confidence_raw", "normal")

#: Decode threads of :meth:`Prior.load`: one per core (bench/bench_reader.py --sweep:
#: on 2 cores, 2 threads beat 1 by 1.1-2.2 x cold and warm, 4 and 8 are slower).
READ_THREADS = max(1, min(8, os.cpu_count() or 1))


def _empty(shape: tuple, dtype) -> np.ndarray:
    """An uninitialised array for a map, in its own anonymous memory map when large.

    numpy asks the kernel for transparent huge pages for large arrays; where
    first touching a huge page is slow (measured on this project's VMs: a
    scene's maps took 2-7 x longer to fill than in 4 KiB pages, bench_reader.py)
    that, not the decoding, sets the load time. A map's own mapping is in
    4 KiB pages, faulted in by the kernel in one call where it can
    (``MAP_POPULATE``: a view's maps, 38 MB, in 22-25 ms where faulting them
    page by page as they are decoded took 38-49), and freed with the array.
    """
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < 1 << 21:
        return np.empty(shape, dtype)
    return np.frombuffer(mmap.mmap(-1, nbytes, flags=_MAP_FLAGS), dtype).reshape(shape)


_MAP_FLAGS = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_POPULATE


def _allocator(device):
    """``alloc(shape, dtype) -> (host, numpy view to decode into)`` and ``finish(host)``."""
    if device is None:

        def numpy_array(shape, dtype):
            out = _empty(shape, dtype)
            return out, out

        return numpy_array, lambda host: host
    try:
        import torch
    except ImportError:
        raise InputError(
            "load(device=...): torch is not installed; pip install 'priorbake[torch]' or drop device"
        ) from None
    device = torch.device(device)
    pinned = device.type == "cuda"

    def tensor(shape, dtype):
        name = np.dtype(dtype).name
        if name not in _TORCH_DTYPES:
            raise InputError(
                f"load(device=...): dtype {name} has no torch tensor here; use float32"
            )
        host = torch.empty(shape, dtype=getattr(torch, _TORCH_DTYPES[name]), pin_memory=pinned)
        return host, host.numpy()

    if device.type == "cpu":
        return tensor, lambda host: host
    return tensor, lambda host: host.to(device, non_blocking=pinned)


_TORCH_DTYPES = {"float32": "float32", "float16": "float16", "float64": "float64"}


def open_cache(path: str | Path) -> Cache:
    """Open a cache store for reading; validates its attributes and version.

    ``path`` is a ``.zarr`` folder or a URL (``s3://bucket/priors/dtu/scan24.zarr``,
    through zarr's fsspec store; the ``s3`` extra).
    """
    return Cache(path)


class Cache:
    """A scene's cache: cameras and prior groups."""

    def __init__(self, path: str | Path):
        self.path = path if remote.is_remote(path) else Path(path)
        if not remote.exists(remote.join(self.path, "zarr.json")):
            holder = None if remote.is_remote(self.path) else lock_holder(self.path)
            if holder is not None:
                raise InputError(
                    f"{self.path}: the cache is being created by a running priorbake ({holder}); "
                    f"open it when that run has finished"
                )
            raise InputError(
                f"{self.path}: no cache there; run `priorbake run` first or check the path"
            )
        group = open_group(self.path, "r")
        try:
            root = read_element("root", dict(group.attrs.get("priorbake", {})), self.path)
            for name in sorted(group["priors"].group_keys()) if "priors" in group else []:
                where = remote.join(self.path, "priors", name)
                attrs = dict(group["priors"][name].attrs.get("priorbake_prior", {}))
                read_element("prior", attrs, where, default_version=root.attrs["version"])
        except NeedsMigration:
            # Written by an older priorbake: upgraded in place under the writer's lock.
            from priorbake.cache.writer import migrate

            migrate(self.path)
            group = open_group(self.path, "r")
            root = read_element("root", dict(group.attrs.get("priorbake", {})), self.path)
        self.group = group
        self.attrs = root.attrs
        self.version = root.version
        problems = camera_problems(group["cameras"]) if "cameras" in group else []
        if problems:
            raise InputError(
                f"{problems[0]}; rerun `priorbake run` on the scene to write the cameras again"
            )
        try:
            cams = group["cameras"]
            self.names: list[str] = list(cams.attrs["names"])
            self.sizes = np.asarray(cams["sizes"][...], dtype=np.int32)
            self.K = np.asarray(cams["K"][...], dtype=np.float64)
            self.cam_from_world = np.asarray(cams["cam_from_world"][...], dtype=np.float64)
        except KeyError as exc:
            raise InputError(
                f"{self.path}: the store has no cameras ({exc}); it is damaged or was written "
                f"by a run that did not commit: rerun `priorbake run` on it"
            ) from None

    @property
    def scene(self) -> dict:
        return dict(self.attrs["scene"])

    @property
    def priors(self) -> list[str]:
        if "priors" not in self.group:
            return []
        return sorted(self.group["priors"].group_keys())

    def image_path(self, index: int | str, scene_root: str | Path | None = None) -> Path:
        """The view's image file as the bake recorded it (under ``scene_root`` when the
        scene folder moved)."""
        scene = self.scene
        image_dir = Path(scene.get("image_dir") or scene["source"])
        if scene_root is not None:
            try:
                image_dir = Path(scene_root) / image_dir.relative_to(Path(scene["source"]))
            except ValueError:  # images kept outside the scene folder stay where they were
                pass
        return image_dir / self.names[self.index(index)]

    def image_sizes(self, scene_root: str | Path | None = None) -> np.ndarray:
        """(N, 2) int32 (width, height) of the images the maps were baked from: ``sizes``
        unless the bake ran at ``--scale``; then each image file's own size (its header),
        or, where the file is gone, the stored size over the scale, rounded."""
        from priorbake.scene.images import read_image_size

        scale = float(self.scene.get("scale") or 1.0)
        if scale == 1.0:
            return self.sizes.copy()
        sizes = np.rint(self.sizes / scale).astype(np.int32)
        for i in range(len(self)):
            path = self.image_path(i, scene_root)
            if path.is_file():
                sizes[i] = read_image_size(path)
        return sizes

    def prior(self, name: str) -> Prior:
        if name not in self.priors:
            have = ", ".join(self.priors) or "none"
            raise InputError(
                f"{self.path}: no prior '{name}' (the cache has: {have}); bake it with `priorbake run --model {name}`"
            )
        return Prior(self, name)

    def index(self, key: int | str) -> int:
        if isinstance(key, (int, np.integer)):
            i = int(key)
            if not -len(self.names) <= i < len(self.names):
                raise IndexError(f"view {i} out of range for {len(self.names)} views")
            return i % len(self.names)
        try:
            return self.names.index(key)
        except ValueError:
            raise KeyError(
                f"no view named {key!r} in {self.path} (names look like {self.names[0]!r})"
            ) from None

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"Cache({str(self.path)!r}, scene={self.scene['id']!r}, views={len(self)}, priors={self.priors})"


class Prior:
    """One prior group: ``prior[i]`` or ``prior[name]`` gives a :class:`PriorView`."""

    def __init__(self, cache: Cache, name: str):
        self.cache = cache
        self.name = name
        try:
            self.group = cache.group["priors"][name]
        except KeyError:
            raise InputError(
                f"{cache.path}: prior '{name}' is being replaced by a running priorbake "
                f"(`--force`); open the cache again"
            ) from None
        element = read_element(
            "prior",
            dict(self.group.attrs.get("priorbake_prior", {})),
            remote.join(cache.path, "priors", name),
            default_version=cache.attrs["version"],
        )
        self.attrs = element.attrs
        self.version = element.version
        self.complete_views = element.version >= (1, 1)
        self.arrays = set(self.attrs["arrays"])
        self._readers: dict[str, ChunkReader] = {}
        # map -> the view whose chunk of it was read last (to see reads in order)
        self._last_read: dict[str, int] = {}

    def _chunk_reader(self, name: str) -> ChunkReader:
        reader = self._readers.get(name)
        if reader is None:
            reader = self._readers[name] = ChunkReader(self.group[name], self.cache.names)
        return reader

    def _chunk(self, name: str, index: int) -> np.ndarray:
        return self._chunk_reader(name).read(index, required=self._required(index))

    def _required(self, index: int) -> bool:
        # Every chunk of a view marked done exists (format 1.1): a missing one is damage.
        return self.complete_views and bool(self.done[index])

    @property
    def alignment(self) -> np.ndarray:
        """(N, 3) float64 scale, shift, rmse per view (NaN for views not done)."""
        out = np.full((len(self), 3), np.nan)
        for i in np.flatnonzero(self.done):
            out[i] = np.asarray(self._chunk("alignment", int(i)), dtype=np.float64).reshape(3)
        return out

    @property
    def alignment_method(self) -> np.ndarray | None:
        """(N,) uint8 code of how each view was aligned (``depth.alignment.acceptance.codes``
        in the attributes names them), or None for a prior written before it existed."""
        if "alignment_method" not in self.arrays:
            return None
        return read_scalars(self.group["alignment_method"], self.cache.names)

    def validate_chunks(self) -> list[str]:
        """Decode every chunk of the views marked done; one problem per damaged chunk.

        Damaged views count as not done for this object from then on, so that
        reports built on it skip them instead of raising.
        """
        damaged = damaged_views(
            self.group, self.cache.names, decode=True, complete_views=self.complete_views
        )
        if damaged:
            done = self.done.copy()
            done[list(damaged)] = False
            self.__dict__["done"] = done
        return [problem for i in sorted(damaged) for problem in damaged[i]]

    @cached_property
    def done(self) -> np.ndarray:
        return read_flags(self.group["done"])

    @property
    def names(self) -> list[str]:
        return self.cache.names

    def state(self, key: str) -> np.ndarray | None:
        """Per-view state ``state/<key>`` (N,): ``method``, ``failure``, ``failure_code``,
        ``normal_source``, ...; None when the prior has none."""
        if "state" not in self.group or key not in self.group["state"]:
            return None
        return read_scalars(self.group["state"][key], self.cache.names)

    def __len__(self) -> int:
        return len(self.cache)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def load(
        self,
        maps: tuple[str, ...] = ("depth", "confidence", "normal"),
        views=None,
        *,
        dtype=np.float32,
        device=None,
        threads: int | None = None,
    ) -> dict[str, list]:
        """Many views' maps at once, for trainers that load a scene up front.

        The same maps as ``prior[i]`` per view, without building the views.
        Each map is decoded straight into its own array (no intermediate copy
        of its size), by ``threads`` decode threads.

        Args:
            maps: map names (``depth``, ``depth_model``, ``confidence``,
                ``confidence_raw``, ``normal``).
            views: view indices or names (default: all).
            dtype: the arrays' dtype; None keeps the stored one (float16 for
                confidence and normals).
            device: None for numpy arrays; a torch device (``"cpu"``,
                ``"cuda"``, ``torch.device``) for torch tensors on it (needs the
                ``torch`` extra). For a CUDA device the maps are decoded into
                pinned host memory and copied without blocking.
            threads: decode threads (default :data:`READ_THREADS`).
        Returns:
            ``{map: [array per view]}`` at each view's own size ((H, W) or
            (H, W, 3)); None for maps the prior lacks.
        """
        unknown = [m for m in maps if m not in _MAPS]
        if unknown:
            raise InputError(f"load: unknown map {unknown[0]!r} (maps: {', '.join(_MAPS)})")
        threads = READ_THREADS if threads is None else int(threads)
        if threads < 1:
            raise InputError(f"load: threads must be at least 1, got {threads}")
        indices = list(range(len(self))) if views is None else [self.cache.index(v) for v in views]
        present = [m for m in maps if m in self.arrays]
        readers = {name: self._chunk_reader(name) for name in present}
        _ = self.done  # read once, before the decode threads ask for it
        allocate, finish = _allocator(device)

        def one(task):
            name, i = task
            reader = readers[name]
            width, height = (int(v) for v in self.cache.sizes[i])
            stored = np.dtype(str(self.group[name].dtype)) if not reader.supported else reader.dtype
            target = stored if dtype is None else np.dtype(dtype)
            shape = (height, width, 3) if name == "normal" else (height, width)
            host, view = allocate(shape, target)
            reader.read_into(i, view, required=self._required(i))
            return finish(host)

        # Reads in flight overlap the disk with decoding (Blosc on a worker
        # thread and the file reads release the GIL); results come back in order.
        tasks = [(name, i) for name in present for i in indices]
        if threads == 1 or len(tasks) <= 1:
            results = [one(t) for t in tasks]
        else:
            with ThreadPoolExecutor(max_workers=threads) as pool:
                results = list(pool.map(one, tasks))
        out: dict[str, list] = {}
        for k, name in enumerate(present):
            out[name] = results[k * len(indices) : (k + 1) * len(indices)]
        for name in maps:
            out.setdefault(name, [None] * len(indices))
        return out

    def __getitem__(self, key: int | str) -> PriorView:
        i = self.cache.index(key)
        width, height = (int(s) for s in self.cache.sizes[i])

        def load(name: str) -> np.ndarray | None:
            if name not in self.arrays:
                return None
            out = _empty((height, width, 3) if name == "normal" else (height, width), np.float32)
            reader = self._chunk_reader(name)
            if self._last_read.get(name) == i - 1:
                # Views read in order: the next one's chunk comes off the disk
                # while this one decodes.
                reader.read_ahead(i + 1)
            self._last_read[name] = i
            reader.read_into(i, out, required=self._required(i))
            return out

        return PriorView(
            index=i,
            name=self.cache.names[i],
            size=(width, height),
            K=self.cache.K[i].copy(),
            cam_from_world=self.cache.cam_from_world[i].copy(),
            alignment=np.asarray(self._chunk("alignment", i), dtype=np.float64).reshape(3),
            done=bool(self.done[i]),
            loader=load,
        )

    def __repr__(self) -> str:
        return f"Prior({self.name!r}, model={self.attrs['model']!r}, done={int(self.done.sum())}/{len(self)})"


class PriorView:
    """One view of a prior; its maps are read from the store when first used.

    Attributes:
        index, name: the view. size: (width, height) of the maps.
        K: (3, 3) float64 intrinsics of the maps. cam_from_world: (3, 4) float64.
        depth: (H, W) float32 in scene units (NaN where not aligned), or None.
        depth_model: (H, W) float32 raw model depth or disparity, or None.
        confidence: (H, W) float32 in [0, 1], or None (monocular priors).
        confidence_raw: (H, W) float32, or None. normal: (H, W, 3) float32 or None.
        alignment: (3,) float64 scale, shift, rmse (NaN where not aligned).
        done: whether the view was written.
    """

    def __init__(
        self,
        *,
        index: int,
        name: str,
        size: tuple[int, int],
        K: np.ndarray,
        cam_from_world: np.ndarray,
        alignment: np.ndarray,
        done: bool,
        loader=None,
        maps: dict | None = None,
    ):
        self.index, self.name, self.size = index, name, tuple(size)
        self.K, self.cam_from_world = K, cam_from_world
        self.alignment, self.done = alignment, done
        self._loader = loader
        self._maps = dict(maps or {})

    def _map(self, name: str) -> np.ndarray | None:
        if name not in self._maps:
            self._maps[name] = self._loader(name) if self._loader is not None else None
        return self._maps[name]

    depth = property(lambda self: self._map("depth"))
    depth_model = property(lambda self: self._map("depth_model"))
    confidence = property(lambda self: self._map("confidence"))
    confidence_raw = property(lambda self: self._map("confidence_raw"))
    normal = property(lambda self: self._map("normal"))

    def __repr__(self) -> str:
        return f"PriorView({self.name!r}, size={self.size}, done={self.done})"

    def resized(self, width: int, height: int) -> PriorView:
        """The maps and K at a training resolution.

        Depth is resampled edge-aware (never blurred across depth edges),
        confidence bilinearly, normals bilinearly and re-normalised.
        """
        from priorbake.geometry.resample import (
            resize_depth_edge_aware,
            resize_map,
            resize_normals,
            scale_intrinsics,
        )

        if int(width) <= 0 or int(height) <= 0:
            raise InputError(f"resized: width and height must be positive, got {width}x{height}")
        size = (int(width), int(height))

        def depth_like(x):
            return None if x is None else resize_depth_edge_aware(x, size).astype(np.float32)

        def smooth(x):
            return (
                None
                if x is None
                else resize_map(x, size, interpolation="linear").astype(np.float32)
            )

        return PriorView(
            index=self.index,
            name=self.name,
            size=size,
            K=scale_intrinsics(self.K, (int(self.size[0]), int(self.size[1])), size),
            cam_from_world=self.cam_from_world,
            alignment=self.alignment,
            done=self.done,
            maps={
                "depth": depth_like(self.depth),
                "depth_model": depth_like(self.depth_model),
                "confidence": smooth(self.confidence),
                "confidence_raw": smooth(self.confidence_raw),
                "normal": None
                if self.normal is None
                else resize_normals(self.normal, size).astype(np.float32),
            },
        )
