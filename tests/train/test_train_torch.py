"""priorbake.train.torch_losses: agrees with the numpy library, differentiable, batched over views."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch extra not installed")

import priorbake.train as tn  # noqa: E402
import priorbake.train.torch_losses as tt  # noqa: E402
from priorbake.errors import ShapeError  # noqa: E402
from priorbake.geometry.cameras import pixel_rays  # noqa: E402

V, H, W = 3, 20, 26
K = np.array([[40.0, 0.0, 13.0], [0.0, 44.0, 10.5], [0.0, 0.0, 1.0]])
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_views(seed):
    rng = np.random.default_rng(seed)
    n_gs = _unit(rng.normal(size=(V, H, W, 3)))
    d_gs = rng.uniform(1.0, 3.0, size=(V, H, W))
    n_d = _unit(n_gs + 0.2 * rng.normal(size=n_gs.shape))
    n_p = _unit(n_gs + 0.3 * rng.normal(size=n_gs.shape))
    d_p = d_gs * 1.1 + rng.normal(0, 0.05, size=d_gs.shape)
    conf = rng.uniform(0.0, 1.0, size=(V, H, W))
    image = rng.uniform(0.0, 1.0, size=(V, H, W, 3))
    mask = rng.uniform(size=(V, H, W)) > 0.2
    n_p[0, 3, 4] = np.nan  # holes in the priors
    d_p[1, 5, :] = np.nan
    conf[2, 0, 0] = np.nan
    return n_gs, n_d, d_gs, n_p, d_p, conf, image, mask


def _t(a, device="cpu"):
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


@pytest.mark.parametrize("k", [2999, 3000, 4000, 9000])
def test_confidence_weight_agrees(k):
    conf = _random_views(0)[5]
    np.testing.assert_allclose(
        tt.confidence_weight(_t(conf), k).numpy(), tn.confidence_weight(conf, k), rtol=0, atol=1e-12
    )
    assert tt.confidence_weight(_t(conf), 7000, end=6000).abs().sum() == 0


def test_align_depth_agrees_and_recovers_affine():
    rng = np.random.default_rng(1)
    truth = rng.uniform(1.0, 4.0, size=(V, H, W))
    prior = (truth - np.array([0.5, -1.0, 2.0])[:, None, None]) / np.array([2.0, 0.3, 1.5])[
        :, None, None
    ]
    prior[0, 2, 2] = np.nan
    mask = rng.uniform(size=(V, H, W)) > 0.5
    mask[2] = False  # an empty view keeps the prior
    a_np, s_np, t_np = tn.align_depth(prior, truth, mask)
    a_t, s_t, t_t = tt.align_depth(_t(prior), _t(truth), _t(mask))
    assert s_t.shape == (V,) and a_t.shape == (V, H, W)
    np.testing.assert_allclose(s_t.numpy(), s_np, atol=1e-12)
    np.testing.assert_allclose(t_t.numpy(), t_np, atol=1e-12)
    np.testing.assert_allclose(a_t.numpy(), a_np, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(s_t.numpy(), [2.0, 0.3, 1.0], rtol=1e-12)
    np.testing.assert_allclose(t_t.numpy(), [0.5, -1.0, 0.0], atol=1e-12)


def test_normals_from_depth_agrees_with_numpy_and_plane():
    rng = np.random.default_rng(2)
    depth = rng.uniform(1.0, 3.0, size=(V, H, W))
    depth[1, 4, 7] = np.nan
    out = tt.normals_from_depth(_t(depth), _t(K))
    assert out.shape == (V, H, W, 3) and out.dtype == torch.float64
    for v in range(V):
        # numpy returns float32, so compare at float32 resolution here and float64 below.
        np.testing.assert_allclose(
            out[v].numpy(), tn.normals_from_depth(depth[v], K), atol=1e-6, equal_nan=True
        )
    Ks = np.stack([K, K * [[2], [2], [1]], K])
    per_view = tt.normals_from_depth(_t(depth), _t(Ks))
    np.testing.assert_allclose(per_view[0].numpy(), out[0].numpy(), atol=1e-14, equal_nan=True)
    normal = _unit(np.array([0.3, 0.2, -1.0]))
    plane = -2.0 / (pixel_rays(K, (W, H)) @ normal)
    n = tt.normals_from_depth(_t(plane), _t(K)).numpy()
    np.testing.assert_allclose(
        n[1:-1, 1:-1], np.broadcast_to(normal, (H - 2, W - 2, 3)), atol=1e-12
    )
    assert np.isnan(n[0]).all() and np.isnan(n[:, -1]).all()


def test_image_edge_weight_agrees():
    image = _random_views(3)[6]
    np.testing.assert_allclose(
        tt.image_edge_weight(_t(image)).numpy(), tn.image_edge_weight(image), atol=1e-12
    )


@pytest.mark.parametrize("with_conf", [True, False])
@pytest.mark.parametrize("with_extras", [True, False])
def test_geometric_loss_agrees_in_float64(with_conf, with_extras):
    n_gs, n_d, d_gs, n_p, d_p, conf, image, mask = _random_views(4)
    kwargs = dict(lambda_normal=0.2, lambda_depth=0.07, start=1000, period=2000)
    conf_arg = conf if with_conf else None
    if with_extras:
        kwargs.update(image=image, mask=mask)
    expected = tn.geometric_loss(n_gs, n_d, d_gs, n_p, d_p, conf_arg, 5100, **kwargs)
    torch_kwargs = {k: (_t(v) if isinstance(v, np.ndarray) else v) for k, v in kwargs.items()}
    got = tt.geometric_loss(
        _t(n_gs), _t(n_d), _t(d_gs), _t(n_p), _t(d_p),
        None if conf_arg is None else _t(conf_arg), 5100, **torch_kwargs,
    )  # fmt: skip
    assert got.ndim == 0 and got.dtype == torch.float64
    assert expected > 0
    assert abs(got.item() - expected) <= 1e-6 * max(1.0, abs(expected))


@pytest.mark.parametrize("device", DEVICES)
def test_gradients_flow_and_stay_finite(device):
    n_gs, _, d_gs, n_p, d_p, conf, image, _ = _random_views(5)
    rendered_normal = _t(n_gs, device).float().requires_grad_(True)
    rendered_depth = _t(d_gs, device).float().requires_grad_(True)
    depth_normal = tt.normals_from_depth(rendered_depth, _t(K, device).float())
    aligned, _, _ = tt.align_depth(
        _t(d_p, device).float(), rendered_depth.detach(), _t(conf, device) > 0.5
    )
    loss = tt.geometric_loss(
        rendered_normal, depth_normal, rendered_depth, _t(n_p, device).float(), aligned,
        _t(conf, device).float(), 6000, image=_t(image, device).float(),
    )  # fmt: skip
    loss.backward()
    for grad in (rendered_normal.grad, rendered_depth.grad):
        assert grad is not None and torch.isfinite(grad).all()
        assert grad.abs().sum() > 0
    # The NaN hole of the prior normal sends no gradient into the rendered normal.
    assert rendered_normal.grad[0, 3, 4].abs().sum() == 0


def test_loss_zero_before_start_and_for_perfect_prior():
    n_gs, _, d_gs, _, _, conf, _, _ = _random_views(6)
    n, d, c = _t(n_gs), _t(d_gs), _t(conf)
    before = tt.geometric_loss(n, n, d, n, d + 1, c, 2999)
    assert before.ndim == 0 and before.item() == 0.0
    assert tt.geometric_loss(n, n, d, n, d, c, 6000).item() == 0.0
    assert tt.geometric_loss(n, n, d, n, d + 0.5, c, 6000).item() == pytest.approx(
        0.1 * 0.5 * conf[np.isfinite(conf)].mean(), rel=1e-12
    )


def test_shape_and_type_errors_match_numpy_messages():
    n = torch.zeros((2, 4, 5, 3))
    d = torch.ones((2, 4, 5))
    with pytest.raises(ShapeError) as err:
        tt.geometric_loss(n, n, d, n, d[0], None, 4000)
    assert str(err.value) == "prior_depth: expected shape (2, 4, 5), got (4, 5)"
    with pytest.raises(ShapeError) as err:
        tt.geometric_loss(n, n, d, n, d, d.long(), 4000)
    assert str(err.value) == "confidence: expected a floating dtype, got torch.int64"
    with pytest.raises(ShapeError) as err:
        tt.align_depth(d, d, d)
    assert str(err.value) == "mask: expected dtype bool, got torch.float32"
    with pytest.raises(ShapeError) as err:
        tt.align_depth(d.numpy(), d, d > 0)
    assert str(err.value) == "prior: expected a torch.Tensor, got ndarray"
    with pytest.raises(ShapeError) as err:
        tt.normals_from_depth(d, torch.eye(4))
    assert str(err.value) == "K: expected shape (3, 3) or (2, 3, 3), got (4, 4)"
