"""The read path: direct chunk decoding, the torch hand-off, checksums, plain zarr clients."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from priorbake.cache import open_cache
from priorbake.errors import InputError
from tests.cache.test_cache import make_scene, maps_for, write_all


@pytest.fixture
def cache_path(tmp_path):
    scene = make_scene(tmp_path / "scene")
    path = tmp_path / "c.zarr"
    write_all(path, scene)
    return path, scene


def test_plain_zarr_client_reads_the_same_maps(cache_path):
    path, scene = cache_path
    prior = open_cache(path).prior("p")
    for name in ("depth", "confidence", "normal"):
        arr = zarr.open_array(str(path / "priors" / "p" / name), mode="r")
        assert type(arr.metadata.codecs[-1]).__name__ == "Crc32cCodec"
        for i, view in enumerate(scene.views):
            w, h = view.size
            expect = getattr(prior[i], name)
            np.testing.assert_array_equal(np.asarray(arr[i])[:h, :w].astype(np.float32), expect)


def test_load_threads_and_dtypes_agree_with_views(cache_path):
    path, scene = cache_path
    prior = open_cache(path).prior("p")
    one = prior.load(("depth", "confidence", "normal", "depth_model"), threads=1)
    many = prior.load(("depth", "confidence", "normal", "depth_model"), threads=3)
    stored = prior.load(("confidence", "normal"), dtype=None)
    for i, view in enumerate(scene.views):
        w, h = view.size
        for name in ("depth", "confidence", "normal", "depth_model"):
            np.testing.assert_array_equal(one[name][i], many[name][i])
            np.testing.assert_array_equal(one[name][i], getattr(prior[i], name))
            assert one[name][i].dtype == np.float32 and one[name][i].shape[:2] == (h, w)
        assert stored["normal"][i].dtype == np.float16
        np.testing.assert_array_equal(stored["normal"][i].astype(np.float32), one["normal"][i])
        np.testing.assert_allclose(one["depth"][i], maps_for(view, i)["depth"], rtol=0)
    with pytest.raises(InputError) as err:
        prior.load(threads=0)
    assert str(err.value) == "load: threads must be at least 1, got 0"


def test_load_to_torch_tensors(cache_path):
    torch = pytest.importorskip("torch", reason="the torch extra is not installed")
    path, scene = cache_path
    prior = open_cache(path).prior("p")
    arrays = prior.load()
    tensors = prior.load(device="cpu")
    for name in ("depth", "confidence", "normal"):
        for i in range(len(scene.views)):
            t = tensors[name][i]
            assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
            assert t.device.type == "cpu" and t.is_contiguous()
            np.testing.assert_array_equal(t.numpy(), arrays[name][i])


def test_damaged_chunk_is_named(cache_path):
    path, _ = cache_path
    chunk = path / "priors" / "p" / "depth" / "c" / "1" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    prior = open_cache(path).prior("p")
    np.testing.assert_array_equal(prior[0].depth, prior.load(("depth",), views=[0])["depth"][0])
    with pytest.raises(InputError) as err:
        prior[1].depth  # noqa: B018
    assert str(err.value) == (
        f"{path / 'priors' / 'p' / 'depth'}: the chunk of view 1 (0001.png) fails its crc32c "
        f"checksum (corrupt or truncated); rerun `priorbake run` on the scene to re-bake the view"
    )
    with pytest.raises(InputError):
        prior.load(("depth",))
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_array(str(path / "priors" / "p" / "depth"), mode="r")[1]


def test_views_read_in_order_ask_for_the_next_chunk_ahead(cache_path, monkeypatch):
    import os

    from priorbake.cache import store

    path, scene = cache_path
    advised: list[tuple[str, int]] = []
    real = os.posix_fadvise

    def spy(fd, offset, length, advice):
        advised.append((os.readlink(f"/proc/self/fd/{fd}"), advice))
        return real(fd, offset, length, advice)

    monkeypatch.setattr(store.os, "posix_fadvise", spy)
    prior = open_cache(path).prior("p")
    depth = path.resolve() / "priors" / "p" / "depth" / "c"
    for i in range(len(scene.views)):
        expected = maps_for(scene.views[i], i)["depth"]
        np.testing.assert_array_equal(prior[i].depth, expected)
    # view 0 gives no order yet, view 1 asks for view 2, view 2 for a view there is not
    assert advised == [(str(depth / "2" / "0" / "0"), os.POSIX_FADV_WILLNEED)]
    advised.clear()
    for i in (2, 0, 1):  # out of order: 0 after 2 is not the next, 1 after 0 is
        w, h = scene.views[i].size
        assert prior[i].confidence.shape == (h, w)
    assert advised == [
        (str(path.resolve() / "priors/p/confidence/c/2/0/0"), os.POSIX_FADV_WILLNEED)
    ]
    advised.clear()
    assert [prior[i].normal.shape[2] for i in (2, 0)] == [3, 3]
    assert advised == []


def test_alignment_method_and_state_read_what_zarr_reads(tmp_path):
    """Prior.alignment_method and Prior.state read the per-view chunk files
    themselves; a plain zarr client reads the same values."""
    from priorbake.cache import CacheWriter
    from tests.cache.test_cache import ATTRS

    scene = make_scene(tmp_path / "scene")
    path = tmp_path / "c.zarr"
    with CacheWriter(path, scene) as cw:
        pw = cw.prior("p", ATTRS, has_confidence=True)
        for i, view in enumerate(scene.views[:2]):
            pw.write_view(i, **maps_for(view, i), alignment_method=3 - i, state={"method": f"m{i}"})
        pw.finish()
        cw.finish()
    prior = open_cache(path).prior("p")
    group = zarr.open_group(str(path), mode="r")["priors/p"]
    # The third view was never written: the fill values, as zarr reads them.
    assert prior.alignment_method.tolist() == np.asarray(group["alignment_method"][...]).tolist()
    assert prior.alignment_method.tolist() == [3, 2, 0]
    assert prior.state("method").tolist() == ["m0", "m1", ""]
    assert prior.state("method").tolist() == np.asarray(group["state/method"][...]).tolist()
    assert prior.state("no-such-key") is None
