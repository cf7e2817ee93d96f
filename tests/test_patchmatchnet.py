"""Tests of ds_pmnet_jax.models.patchmatchnet against the official PatchmatchNet.

References: the recorded inputs, random draws, internals and outputs of the official code
(paper commit c6d2dce, checkpoint model_000007) in ``../shared/reference/patchmatchnet``, its
weights as numpy, the DTU scan24 cameras in ``../shared/data/dtu_scan24``, and closed forms
of the official formulas written out here in numpy.

Inputs fed to our model: images ``imgs_stage0_uint8 / 255``; K and E parsed from ``cams/``
(K scaled by 0.2 in float32 for the 160x120 file); each test first checks that K·E rebuilds
the stored per-stage projection matrices bit for bit, so the cameras are the official ones.
"""

import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from ds_pmnet_jax.data.io import read_cam
from ds_pmnet_jax.models import PatchmatchNet, PatchmatchNetConfig, params_from_state_dict, state_dict_from_params
from ds_pmnet_jax.models import patchmatchnet as pm

_REF = ("reference", "patchmatchnet")


def _npz(name):
    with np.load(shared_path(*_REF, name)) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def state_dict():
    return _npz("model_000007_weights.npz")


@pytest.fixture(scope="module")
def variables(state_dict):
    return params_from_state_dict(state_dict)


def _cameras(rec, k_scale=None):
    """K [V, 3, 3], E [V, 4, 4] (float32) of the record's views, checked against its proj matrices."""
    cams = [read_cam(shared_path("data", "dtu_scan24", "cams", f"{int(i):08d}_cam.txt")) for i in rec["view_ids"]]
    K = np.stack([c.intrinsic for c in cams]).astype(np.float32)
    E = np.stack([c.extrinsic for c in cams]).astype(np.float32)
    if k_scale is not None:
        K[:, :2] *= np.float32(k_scale)
    for s in range(4):
        K_s = K.copy()
        K_s[:, :2] *= np.float32(2.0**-s)
        proj = np.tile(np.eye(4, dtype=np.float32), (len(K), 1, 1))
        proj[:, :3, :4] = np.matmul(K_s, E[:, :3, :4])
        np.testing.assert_array_equal(proj, rec[f"proj_stage{s}"])
    return K, E


def _inputs(rec, k_scale=None):
    K, E = _cameras(rec, k_scale)
    images = rec["imgs_stage0_uint8"].astype(np.float32) / 255.0
    depth_range = np.asarray([[rec["depth_min"], rec["depth_max"]]], np.float32)
    return images[None], K[None], E[None], depth_range


def _forward_fn(max_traces, **kwargs):
    """A fresh jitted forward that fails if it is traced more than ``max_traces`` times."""
    model = PatchmatchNet()

    def forward(variables, images, K, E, depth_range, rand_init):
        return model.apply(variables, images, K, E, depth_range, rand_init=rand_init, **kwargs)

    return jax.jit(chex.assert_max_traces(forward, n=max_traces))


def _stats(name, ours, ref):
    d = np.abs(np.asarray(ours, np.float64) - np.asarray(ref, np.float64))
    s = {"max": d.max(), "mean": d.mean(), "median": np.median(d), "p99": np.percentile(d, 99),
         "frac_gt_1mm": (d > 1.0).mean()}
    print(f"{name:26s} max {s['max']:.3g}  mean {s['mean']:.3g}  median {s['median']:.3g}  "
          f"p99 {s['p99']:.3g}  >1mm {100 * s['frac_gt_1mm']:.3f}%")
    return s


# --- weight conversion --------------------------------------------------------------------------


def test_converter_maps_every_key_and_round_trips_bit_exactly(state_dict, variables):
    assert len(state_dict) == 212
    tracked = [k for k in state_dict if k.endswith("num_batches_tracked")]
    assert len(tracked) == 30
    n_params = sum(int(np.size(a)) for a in jax.tree_util.tree_leaves(variables["params"]))
    assert n_params == 221_925
    n_stats = sum(int(np.size(a)) for a in jax.tree_util.tree_leaves(variables["batch_stats"]))
    assert n_stats == sum(a.size for k, a in state_dict.items() if k.endswith(("running_mean", "running_var")))

    back = state_dict_from_params(variables, prefix="module.")
    assert set(back) == set(state_dict) - set(tracked)
    for key, value in back.items():
        ref = state_dict[key]
        assert value.dtype == ref.dtype and value.shape == ref.shape, key
        assert value.tobytes() == ref.tobytes(), key

    # The layouts, spelled out once per kind of tensor.
    p, bs = variables["params"], variables["batch_stats"]
    np.testing.assert_array_equal(p["feature"]["conv2"]["conv"]["kernel"],
                                  state_dict["module.feature.conv2.conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(p["patchmatch_3"]["evaluation"]["pixel_wise_net"]["conv0"]["conv"]["kernel"],
                                  state_dict["module.patchmatch_3.evaluation.pixel_wise_net.conv0.conv.weight"]
                                  .transpose(2, 3, 4, 1, 0))
    np.testing.assert_array_equal(p["upsample_net"]["deconv"]["transposed_kernel"],
                                  state_dict["module.upsample_net.deconv.weight"].transpose(2, 3, 0, 1))
    np.testing.assert_array_equal(p["upsample_net"]["bn"]["scale"], state_dict["module.upsample_net.bn.weight"])
    np.testing.assert_array_equal(bs["feature"]["conv0"]["bn"]["var"],
                                  state_dict["module.feature.conv0.bn.running_var"])
    assert "propa_conv" not in p["patchmatch_1"]  # stage 1 has no propagation


def test_converter_accepts_the_torch_checkpoint(variables):
    from ds_pmnet_jax.torch_ckpt import load_state_dict

    converted = params_from_state_dict(load_state_dict(shared_path(*_REF, "model_000007.ckpt")))
    same = jax.tree_util.tree_map(lambda a, b: a.tobytes() == b.tobytes(), converted, variables)
    assert all(jax.tree_util.tree_leaves(same))


def test_converter_lists_every_bad_key(state_dict):
    bad = {k[len("module."):]: v for k, v in state_dict.items()}
    del bad["feature.conv3.bn.running_mean"], bad["patchmatch_2.eval_conv.bias"]
    bad["feature.conv11.conv.weight"] = np.zeros((1,), np.float32)
    bad["patchmatch_1.propa_conv.weight"] = np.zeros((12, 16, 3, 3), np.float32)
    bad["upsample_net.res.weight"] = np.zeros((1, 8, 5, 5), np.float32)
    bad["patchmatch_3.eval_conv.weight"] = np.zeros((18, 64, 3), np.float32)
    with pytest.raises(ValueError) as info:
        params_from_state_dict(bad)
    msg = str(info.value)
    for name in ("feature.conv3.bn.running_mean", "patchmatch_2.eval_conv.bias", "feature.conv11.conv.weight",
                 "patchmatch_1.propa_conv.weight", "upsample_net.res.weight", "patchmatch_3.eval_conv.weight"):
        assert name in msg
    assert "[1, 8, 3, 3]" in msg and "[1, 8, 5, 5]" in msg


# --- the official formulas, one at a time -----------------------------------------------------


def test_random_hypotheses_match_readme_formula():
    rec = _npz("scan24_view00_160x120_intermediates.npz")
    u = rec["rand_000"]
    dmin, dmax = rec["depth_min"], rec["depth_max"]
    k = np.arange(48, dtype=np.float32)[:, None, None]
    inv_min, inv_max = np.float32(1) / dmin, np.float32(1) / dmax
    ref = np.float32(1) / (inv_max + (u[0] + k) / np.float32(48) * (inv_min - inv_max))
    np.testing.assert_array_equal(ref, rec["pm3_it1_hyp_init"])  # the README's bit-exact rebuild
    ours = np.asarray(pm.random_hypotheses(jnp.asarray(u), jnp.asarray([dmin]), jnp.asarray([dmax])))[0]
    np.testing.assert_allclose(ours, ref, rtol=5e-7)
    assert (np.diff(ours, axis=0) < 0).all()  # index 0 is the farthest


def test_perturbed_hypotheses_match_official_formula():
    rng = np.random.default_rng(0)
    dmin, dmax, num, scale = 425.0, 935.0, 8, 0.0125
    depth = rng.uniform(dmin, dmax, (2, 5, 6)).astype(np.float32)
    depth[0, 0, 0], depth[0, 0, 1] = dmin + 0.5, dmax - 0.5  # forces clamping at both ends
    ours = np.asarray(pm.perturbed_hypotheses(jnp.asarray(depth), jnp.full((2,), dmin), jnp.full((2,), dmax),
                                              num, scale))
    inv_near, inv_far = 1 / dmin, 1 / dmax
    ref = np.empty((2, num) + depth.shape[1:])
    for i, k in enumerate(range(-num // 2, num // 2)):
        ref[:, i] = 1 / np.clip(1 / depth.astype(np.float64) + k * (inv_near - inv_far) * scale, inv_far, inv_near)
    np.testing.assert_allclose(ours, ref, rtol=2e-6)
    np.testing.assert_allclose(ours[:, num // 2], depth, rtol=2e-6)  # index N/2 is the previous depth
    assert (np.diff(ours, axis=1) <= 0).all()  # descending depth
    np.testing.assert_allclose(ours[0, -1, 0, 0], dmin, rtol=1e-6)
    np.testing.assert_allclose(ours[0, 0, 0, 1], dmax, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(pm.perturbed_hypotheses(jnp.asarray(depth), jnp.full((2,), dmin),
                                                                     jnp.full((2,), dmax), 1, scale))[:, 0], depth)


def test_neighbour_patterns_follow_the_official_lists():
    def official(rows):  # official lists are (dy, dx)
        return np.asarray([(dx, dy) for dy, dx in rows], np.float32)

    d = 4
    ring = [[-d, -d], [-d, 0], [-d, d], [0, -d], [0, d], [d, -d], [d, 0], [d, d]]
    np.testing.assert_array_equal(pm.propagation_pattern(8, d), official(ring))
    np.testing.assert_array_equal(pm.propagation_pattern(16, d), official(ring + [[2 * a, 2 * b] for a, b in ring]))
    np.testing.assert_array_equal(pm.propagation_pattern(4, d), official([[-d, 0], [0, -d], [0, d], [d, 0]]))
    e = 3
    square = [[-e, -e], [-e, 0], [-e, e], [0, -e], [0, 0], [0, e], [e, -e], [e, 0], [e, e]]
    np.testing.assert_array_equal(pm.evaluation_pattern(9, e), official(square))
    outer = [[2 * a, 2 * b] for a, b in square if (a, b) != (0, 0)]
    np.testing.assert_array_equal(pm.evaluation_pattern(17, e), official(square + outer))


def test_sample_positions_reproduce_the_align_corners_mismatch():
    rng = np.random.default_rng(1)
    b, h, w = 1, 6, 10
    pattern = pm.evaluation_pattern(9, 1)
    offsets = rng.normal(0, 2, (b, h, w, 18)).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    intended = np.empty((b, 9, h, w, 2))
    for i, (dx, dy) in enumerate(pattern):
        intended[:, i, ..., 0] = xs + dx + offsets[..., 2 * i]
        intended[:, i, ..., 1] = ys + dy + offsets[..., 2 * i + 1]
    plain = np.asarray(pm.sample_positions(pattern, jnp.asarray(offsets), official=False))
    np.testing.assert_allclose(plain, intended, atol=1e-5)
    mapped = np.asarray(pm.sample_positions(pattern, jnp.asarray(offsets), official=True))
    # grid_sample(align_corners=False) of coordinates normalised by (n - 1) / 2.
    want = intended * np.array([w / (w - 1), h / (h - 1)]) - 0.5
    np.testing.assert_allclose(mapped, want, atol=1e-5)


def test_photometric_confidence_truncates_the_expected_index():
    rng = np.random.default_rng(2)
    logits = rng.normal(0, 2, (2, 8, 4, 5))
    prob = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    prob[0, :, 0, 0] = 0.0
    prob[0, 2, 0, 0], prob[0, 3, 0, 0] = 0.0011, 0.9989  # expected index 2.9989 -> 2, not 3
    prob = prob.astype(np.float32)
    ours = np.asarray(pm.photometric_confidence(jnp.asarray(prob)))
    ref = np.empty(ours.shape)
    for bi, y, x in np.ndindex(ours.shape):
        p = prob[bi, :, y, x].astype(np.float64)
        idx = min(max(int(np.sum(np.arange(8) * p)), 0), 7)
        ref[bi, y, x] = p[max(idx - 1, 0):idx + 3].sum()
    np.testing.assert_allclose(ours, ref, rtol=1e-5)
    np.testing.assert_allclose(ours[0, 0, 0], 1.0, rtol=1e-5)  # window [1, 4] holds both entries


def test_bad_inputs_raise(variables):
    model = PatchmatchNet()
    images = np.zeros((1, 2, 20, 16, 3), np.float32)
    K = np.tile(np.eye(3, dtype=np.float32), (1, 2, 1, 1))
    E = np.tile(np.eye(4, dtype=np.float32), (1, 2, 1, 1))
    dr = np.asarray([[1.0, 2.0]], np.float32)
    with pytest.raises(ValueError, match="multiples of 8"):
        model.apply(variables, images, K, E, dr, key=jax.random.key(0))
    with pytest.raises(ValueError, match="exactly one"):
        model.apply(variables, images[:, :, :16], K, E, dr)
    with pytest.raises(ValueError, match="rand_init"):
        model.apply(variables, images[:, :, :16], K, E, dr, rand_init=np.zeros((1, 48, 3, 2), np.float32))
    with pytest.raises(ValueError, match="groups"):
        PatchmatchNetConfig(groups=(8, 8, 3))
    with pytest.raises(ValueError, match="propagate_neighbors"):
        PatchmatchNetConfig(propagate_neighbors=(16, 6, 0))


# --- layer-by-layer parity at 160x120 -----------------------------------------------------------


@pytest.fixture(scope="module")
def run_160(variables):
    rec = _npz("scan24_view00_160x120_intermediates.npz")
    inputs = _inputs(rec, k_scale=0.2)  # cams_1 (K at 1600 px) x 160/1600 = K_800 x 0.2
    forward = _forward_fn(1, return_intermediates=True)
    out = forward(variables, *inputs, rec["rand_000"])
    return rec, inputs, forward, jax.tree_util.tree_map(np.asarray, out)


@pytest.mark.slow
def test_layer_by_layer_parity_160x120(run_160):
    rec, _, _, out = run_160
    inter = out["intermediates"]
    print()
    # (ours, ref, max |d| bound, p99 bound); depths in mm, everything else unitless or pixels.
    checks = {}
    for s in (3, 2, 1):
        st = inter[f"stage_{s}"]
        chw = lambda a: a[0].transpose(2, 0, 1)  # noqa: E731  [1, h, w, C] -> [C, h, w]
        checks[f"feat_view0_stage{s}"] = (chw(st["ref_feature"]), 1e-4, 1e-4)
        checks[f"pm{s}_eval_offset"] = (chw(st["eval_offset"]), 5e-4, 1e-4)
        if s > 1:
            checks[f"pm{s}_propa_offset"] = (chw(st["propa_offset"]), 5e-4, 1e-4)
        checks[f"pm{s}_feature_weight"] = (st["feature_weight"][0], 1e-4, 1e-5)
        for k in range(len(st["hyp_init"])):
            checks[f"pm{s}_it{k + 1}_hyp_init"] = (st["hyp_init"][k][0], 0.5, 0.02)
            checks[f"pm{s}_it{k + 1}_hyp_eval"] = (st["hyp_eval"][k][0], 0.5, 0.02)
            checks[f"pm{s}_it{k + 1}_prob"] = (st["prob"][k][0], 0.02, 1e-3)
            checks[f"pm{s}_it{k + 1}_depth"] = (out["depths"][f"stage_{s}"][k][0], 0.5, 0.02)
        propagated = sum(h.shape[1] > i.shape[1] for h, i in zip(st["hyp_eval"], st["hyp_init"]))
        assert propagated == int(rec[f"pm{s}_n_propagation_calls"])
    checks["pm3_view_weights"] = (out["view_weights"][0].transpose(2, 0, 1), 1e-4, 1e-5)
    checks["refined_input_depth_stage1"] = (inter["refine_input"][0], 0.5, 0.02)
    checks["depth_refined"] = (out["depth"][0], 0.5, 0.02)
    checks["photometric_confidence"] = (out["confidence"][0], 0.05, 1e-3)
    recorded = {k for k in rec if k.startswith(("feat", "pm", "refined", "depth_refined", "photometric"))}
    assert recorded - {k for k in recorded if k.endswith("n_propagation_calls")} == set(checks)
    for key, (ours, max_bound, p99_bound) in checks.items():
        assert ours.shape == rec[key].shape, key
        s = _stats(key, ours, rec[key])
        assert s["max"] <= max_bound, key
        assert s["p99"] <= p99_bound, key
    assert np.abs(out["confidence"][0] - rec["photometric_confidence"]).mean() < 1e-4


@pytest.mark.slow
def test_jit_traces_once_and_key_path_is_the_documented_draw(run_160, variables):
    rec, inputs, forward, out = run_160
    again = forward(variables, *inputs, np.roll(rec["rand_000"], 1, axis=1))  # same shapes: no new trace
    assert not np.allclose(np.asarray(again["depth"]), out["depth"])

    model = PatchmatchNet()

    def with_key(variables, images, K, E, depth_range, key):
        return model.apply(variables, images, K, E, depth_range, key=key)

    with_key = jax.jit(chex.assert_max_traces(with_key, n=1))
    key = jax.random.key(7)
    by_key = with_key(variables, *inputs, key)
    other = with_key(variables, *inputs, jax.random.key(8))
    u = jax.random.uniform(key, (1, 48, 15, 20), jnp.float32)
    by_draw = forward(variables, *inputs, u)
    np.testing.assert_allclose(np.asarray(by_key["depth"]), np.asarray(by_draw["depth"]), rtol=1e-5)
    assert not np.allclose(np.asarray(other["depth"]), np.asarray(by_key["depth"]))


@pytest.mark.slow
def test_inference_scans_compute_the_unrolled_forward_in_less_memory(variables):
    """``inference_scans`` (the default) against ``False``, the form training computes: the same
    outputs, from a program with loops and a smaller temporary buffer."""
    rec = _npz("scan24_view00_160x120_intermediates.npz")
    inputs = _inputs(rec, k_scale=0.2)
    outs, temps, loops = {}, {}, {}
    for scans in (True, False):
        model = PatchmatchNet(PatchmatchNetConfig(inference_scans=scans))
        compiled = jax.jit(lambda v, *a, model=model: model.apply(v, *a, rand_init=rec["rand_000"])).lower(
            variables, *inputs).compile()
        temps[scans] = compiled.memory_analysis().temp_size_in_bytes
        loops[scans] = compiled.as_text().count(" while(")
        outs[scans] = jax.tree_util.tree_map(np.asarray, compiled(variables, *inputs))
    print(f"\ntemp buffer: {temps[True] / 2**20:.1f} MiB with the scans, {temps[False] / 2**20:.1f} MiB unrolled; "
          f"while loops {loops[True]} / {loops[False]}")
    assert loops[True] >= loops[False] + 1 + 5 + 5  # features, 5 iterations' views, their nets
    assert temps[True] < 0.8 * temps[False]
    # The same function in another order of float32 sums; each iteration starts from the last
    # one's depths, so a rounding difference grows a little from stage to stage.
    diffs = {"view_weights": np.abs(outs[True]["view_weights"] - outs[False]["view_weights"]).max(),
             "prob": np.abs(outs[True]["prob"] - outs[False]["prob"]).max(),
             "confidence (mean)": np.abs(outs[True]["confidence"] - outs[False]["confidence"]).mean(),
             # The window moves where the truncated expected index flips (at integer indices).
             "confidence (share > 1e-3)": (np.abs(outs[True]["confidence"] - outs[False]["confidence"]) > 1e-3).mean()}
    for stage, depths in outs[False]["depths"].items():
        for k, (ours, unrolled) in enumerate(zip(outs[True]["depths"][stage], depths)):
            diffs[f"{stage} it{k + 1} depth (rel)"] = (np.abs(ours - unrolled) / unrolled).max()
    diffs["depth (rel)"] = (np.abs(outs[True]["depth"] - outs[False]["depth"]) / outs[False]["depth"]).max()
    print({k: f"{v:.2g}" for k, v in diffs.items()})
    assert diffs["view_weights"] < 1e-5
    assert diffs["prob"] < 2e-3 and diffs["confidence (mean)"] < 1e-4 and diffs["confidence (share > 1e-3)"] < 1e-3
    assert all(v < 1e-4 for k, v in diffs.items() if k.endswith("(rel)"))


# --- full-size parity ---------------------------------------------------------------------------


@pytest.mark.slow
def test_parity_800x600_three_views_and_own_prng(variables):
    start = time.perf_counter()
    forward = _forward_fn(1)
    print()
    for name in ("scan24_view00.npz", "scan24_view10.npz", "scan24_view23.npz"):
        rec = _npz(name)
        inputs = _inputs(rec)
        t0 = time.perf_counter()
        out = jax.tree_util.tree_map(np.asarray, forward(variables, *inputs, rec["rand_000"]))
        print(f"--- {name}: forward {time.perf_counter() - t0:.1f} s (first call includes compilation)")
        for s, iters in ((3, 2), (2, 2), (1, 1)):
            for k in range(iters):
                stats = _stats(f"depth_stage{s}_iter{k + 1}", out["depths"][f"stage_{s}"][k][0],
                               rec[f"depth_stage{s}_iter{k + 1}"])
                assert stats["p99"] <= 0.5 and stats["frac_gt_1mm"] < 0.01
        stats = _stats("depth_refined", out["depth"][0], rec["depth_refined"])
        assert stats["p99"] <= 0.5 and stats["frac_gt_1mm"] < 0.01
        conf = _stats("photometric_confidence", out["confidence"][0], rec["photometric_confidence"])
        assert conf["mean"] <= 1e-3
        vw = _stats("view_weights_stage3", out["view_weights"][0].transpose(2, 0, 1), rec["view_weights_stage3"])
        assert vw["max"] <= 1e-3
        # The argmax may flip only between (nearly) tied probabilities: past a margin of 0.02
        # between the top two on at most 0.01 % of the pixels (with oneDNN's AVX2 kernels a
        # pixel whose two best hypotheses lie far apart flips; README, "PatchmatchNet parity"),
        # and past 0.1 nowhere.
        prob = np.sort(out["prob"][0], axis=0)
        margin = prob[-1] - prob[-2]
        flipped = out["prob"][0].argmax(axis=0) != rec["stage1_prob_argmax"]
        assert (flipped & (margin > 0.02)).mean() <= 1e-4, np.sort(margin[flipped])[-5:]
        assert not (flipped & (margin > 0.1)).any(), np.sort(margin[flipped])[-5:]
        if name == "scan24_view00.npz":
            view0 = (rec, inputs)

    # Our own PRNG instead of rand_000: a different stratified draw, same network.
    rec, inputs = view0
    u = jax.random.uniform(jax.random.key(0), rec["rand_000"].shape, jnp.float32)
    out = forward(variables, *inputs, u)
    rel = np.abs(np.asarray(out["depth"][0], np.float64) - rec["depth_refined"]) / rec["depth_refined"]
    within = (rel < 0.01).mean()
    print(f"own PRNG (key 0), view 0: refined depth within 1 % of the official on {100 * within:.2f} % of pixels")
    assert within >= 0.95
    print(f"total {time.perf_counter() - start:.1f} s")


@pytest.mark.slow
def test_train_mode_updates_batch_stats(variables):
    model = PatchmatchNet()
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 1, (1, 2, 16, 24, 3)).astype(np.float32)
    K = np.tile(np.asarray([[20.0, 0, 12], [0, 20.0, 8], [0, 0, 1]], np.float32), (1, 2, 1, 1))
    E = np.tile(np.eye(4, dtype=np.float32), (1, 2, 1, 1))
    E[0, 1, 0, 3] = -5.0  # a baseline along x
    dr = np.asarray([[50.0, 200.0]], np.float32)
    out, updates = jax.jit(lambda v, u: model.apply(v, images, K, E, dr, rand_init=u, train=True,
                                                    mutable=["batch_stats"]))(
        variables, rng.uniform(0, 1, (1, 48, 2, 3)).astype(np.float32))
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree_util.tree_leaves(out))
    old = variables["batch_stats"]["feature"]["conv0"]["bn"]["mean"]
    new = np.asarray(updates["batch_stats"]["feature"]["conv0"]["bn"]["mean"])
    assert new.shape == old.shape and not np.allclose(new, old)
    assert jax.tree_util.tree_structure(updates["batch_stats"]) == jax.tree_util.tree_structure(
        jax.tree_util.tree_map(np.asarray, variables["batch_stats"]))
