"""The fixes that let DS-PMNet learn: per-level BatchNorm in the Plane Indicator trunk, a loss
whose balance does not depend on the depth unit, and a propagation read that gives the plane
flow a gradient. Each test reproduces the defect with the old setting and shows it gone with
the new one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ds_pmnet_jax import samplers
from ds_pmnet_jax.data import synthetic
from ds_pmnet_jax.losses import ds_pmnet_loss
from ds_pmnet_jax.models.ds_pmnet import DSPMNet, DSPMNetConfig
from ds_pmnet_jax.modules.plane_indicator import PlaneIndicator

# A small model: the fixes do not depend on the widths.
TINY = DSPMNetConfig(feature_channels=(16, 8, 8, 4), m0=8, m1=(0, 4, 4, 4), m2=(0, 4, 4, 4), groups=(4, 4, 4, 2),
                     num_neighbors=8, corr_radius=2, decoder_width=8, decoder_blocks=2, uncertainty_channels=(4, 4),
                     regulariser_channels=4)


# ---------------------------------------------------------------------------------------------
# Per-level BatchNorm: eval-mode flows are the train-mode flows once the statistics settle
# ---------------------------------------------------------------------------------------------


def _settled_flows(norm: str):
    rng = np.random.default_rng(0)
    # phi_1..phi_3 of a reference; the levels' features differ in scale, as a pyramid's may.
    feats = tuple(jnp.asarray(rng.normal(scale=s, size=(2, 6 * 2 ** k, 8 * 2 ** k, c)), jnp.float32)
                  for k, (c, s) in enumerate(((16, 1.0), (8, 2.0), (8, 0.5))))
    module = PlaneIndicator(num_neighbors=8, corr_radius=2, width=8, num_blocks=2, decoder_norm=norm)
    variables = module.init(jax.random.key(0), feats, train=False)
    # Non-zero predictors (zero at initialisation), so the flows depend on the normalisation.
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: (0.05 * jax.random.normal(jax.random.key(len(jax.tree_util.keystr(path))), x.shape)
                         if "predictor" in jax.tree_util.keystr(path) else x), variables["params"])

    @jax.jit
    def train_step(batch_stats):
        flows, upd = module.apply({"params": params, "batch_stats": batch_stats}, feats, train=True,
                                  mutable=["batch_stats"])
        return flows, upd["batch_stats"]

    batch_stats = variables["batch_stats"]
    for _ in range(150):  # momentum 0.9: 0.9**150 ~ 1e-7 of the initial statistics remain
        train_flows, batch_stats = train_step(batch_stats)
    eval_flows = module.apply({"params": params, "batch_stats": batch_stats}, feats, train=False)
    return train_flows, eval_flows, batch_stats


def test_eval_mode_flows_equal_train_mode_flows_once_statistics_settle():
    train_flows, eval_flows, stats = _settled_flows("per_level")
    assert set(stats["decoder"]["block0"]) == {"bn1", "bn2", "bn3"}
    for level, (a, b) in enumerate(zip(train_flows, eval_flows), start=1):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=2e-3, err_msg=f"level {level}")


def test_one_shared_batchnorm_gives_eval_flows_that_are_not_the_trained_ones():
    """The old trunk: one BatchNorm's running statistics mix three levels."""
    train_flows, eval_flows, stats = _settled_flows("shared")
    assert set(stats["decoder"]["block0"]) == {"bn"}
    worst = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(train_flows, eval_flows))
    assert worst > 0.05, worst


# ---------------------------------------------------------------------------------------------
# The propagation read
# ---------------------------------------------------------------------------------------------


def _bilinear_np(img, x, y):
    """Border-clamped bilinear read of ``img [H, W]`` at float ``x, y`` (numpy reference)."""
    h, w = img.shape
    x = np.clip(x, 0, w - 1)
    y = np.clip(y, 0, h - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def test_coarse_read_is_the_coarse_map_at_half_the_fine_position():
    rng = np.random.default_rng(1)
    coarse = rng.uniform(size=(2, 5, 7)).astype(np.float32)
    offsets = rng.normal(scale=3.0, size=(2, 3, 10, 14, 2)).astype(np.float32)
    out = np.asarray(samplers.flow_gather_coarse(jnp.asarray(coarse), jnp.asarray(offsets)))
    ys, xs = np.mgrid[0:10, 0:14].astype(np.float32)
    for b in range(2):
        for m in range(3):
            ref = _bilinear_np(coarse[b], (xs + offsets[b, m, ..., 0]) / 2, (ys + offsets[b, m, ..., 1]) / 2)
            np.testing.assert_allclose(out[b, m], ref, atol=1e-5)
    # Zero offsets on even pixels read the coarse pixel itself (coarse i is fine 2i).
    zero = np.asarray(samplers.flow_gather_coarse(jnp.asarray(coarse), jnp.zeros((2, 1, 10, 14, 2))))
    np.testing.assert_allclose(zero[:, 0, ::2, ::2], coarse, atol=1e-6)


def test_coarse_read_gives_the_flow_a_gradient_where_the_upsampled_read_gives_none():
    rng = np.random.default_rng(2)
    coarse = jnp.asarray(rng.uniform(size=(1, 6, 6)), jnp.float32)
    # Offsets that stay inside each pixel's own 2x2 block of the upsampled map: (0.2, 0.2) from
    # an even pixel.
    offsets = jnp.full((1, 1, 12, 12, 2), 0.2, jnp.float32)

    def upsampled(o):
        return jnp.sum(samplers.flow_gather(samplers.upsample_nearest(coarse), o)[..., 0:-2:2, 0:-2:2])

    def from_coarse(o):
        return jnp.sum(samplers.flow_gather_coarse(coarse, o)[..., 0:-2:2, 0:-2:2])

    g_up = np.asarray(jax.grad(upsampled)(offsets))[0, 0, 0:-2:2, 0:-2:2]
    g_coarse = np.asarray(jax.grad(from_coarse)(offsets))[0, 0, 0:-2:2, 0:-2:2]
    assert np.all(g_up == 0.0)
    assert np.count_nonzero(g_coarse) == g_coarse.size
    # The coarse read's gradient is the coarse map's slope / 2 (bilinear, closed form).
    c = np.asarray(coarse)[0]
    fy = 0.1
    slope_x = (1 - fy) * (c[:-1, 1:] - c[:-1, :-1]) + fy * (c[1:, 1:] - c[1:, :-1])
    np.testing.assert_allclose(g_coarse[..., 0], slope_x[:5, :5] / 2, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# The loss in mm and in m
# ---------------------------------------------------------------------------------------------


def _scene_batch(scale: float) -> dict:
    """One synthetic reference and two sources with every length multiplied by ``scale``."""
    scene = synthetic.make_scene(synthetic.SceneConfig(height=32, width=40, num_views=3, seed=3))
    E = scene.E.astype(np.float64).copy()
    E[:, :3, 3] *= scale
    return {
        "images": jnp.asarray(scene.images[None].astype(np.float32) / 255.0),
        "K": jnp.asarray(scene.K[None], jnp.float32),
        "E": jnp.asarray(E[None], jnp.float32),
        "depth_range": jnp.asarray([scene.depth_range], jnp.float32) * scale,
        "depth_gt": jnp.asarray(scene.depths[0][None]) * scale,
    }


def test_loss_and_gradients_do_not_depend_on_the_depth_unit():
    model = DSPMNet(TINY)
    metres, millimetres = _scene_batch(1.0), _scene_batch(1000.0)
    variables = jax.jit(lambda k: model.init({"params": k}, metres["images"], metres["K"], metres["E"],
                                             metres["depth_range"], key=jax.random.key(1)))(jax.random.key(0))
    units = tuple(TINY.unit(level) for level in range(1, 5))

    @jax.jit
    def loss_and_grad(b):
        def loss_fn(params):
            out, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, b["images"], b["K"],
                                 b["E"], b["depth_range"], key=jax.random.key(2), train=True, mutable=["batch_stats"])
            loss, parts = ds_pmnet_loss(out, b["depth_gt"], b["depth_range"], units=units, depth_units="range")
            _, literal = ds_pmnet_loss(out, b["depth_gt"], b["depth_range"], units=units, depth_units="dataset")
            return loss, (parts, literal)
        return jax.value_and_grad(loss_fn, has_aux=True)(variables["params"])

    (lm, (pm, literal_m)), gm = loss_and_grad(metres)
    (lmm, (pmm, literal_mm)), gmm = loss_and_grad(millimetres)
    gm, gmm = (np.concatenate([np.ravel(g) for g in jax.tree_util.tree_leaves(g)]) for g in (gm, gmm))
    # In range units the loss and every gradient are the same in m and in mm.
    assert float(lmm) == pytest.approx(float(lm), rel=1e-4)
    assert float(pmm["depth"]) == pytest.approx(float(pm["depth"]), rel=1e-4)
    assert float(pmm["nll"]) == pytest.approx(float(pm["nll"]), rel=1e-4)
    np.testing.assert_allclose(gmm, gm, rtol=2e-3, atol=2e-5 * np.max(np.abs(gm)))
    # In the data's units (the paper as printed) L_depth scales with the unit while the NLL does
    # not: the balance of the two terms changes by the factor 1000.
    assert float(literal_mm["depth"]) == pytest.approx(1000.0 * float(literal_m["depth"]), rel=1e-4)
    assert float(literal_mm["nll"]) == pytest.approx(float(literal_m["nll"]), rel=1e-4)
