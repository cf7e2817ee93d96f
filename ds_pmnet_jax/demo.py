"""A classical (non-learned) PatchMatch MVS on a built-in synthetic scene, driven by the
package's pure samplers: stratified initialisation, ring propagation, Laplace perturbation and
per-pixel hypothesis warping. It needs no data and no weights, and shows what the samplers do.

    python -m ds_pmnet_jax.demo --out outputs/demo

Matching cost: 1 - ZNCC over a square window of the grey images, averaged over the source
views where the warp is valid. Each iteration keeps the best hypothesis per pixel
(winner-take-all) and shrinks the perturbation spread. Prints the depth error against the
exact ground truth after each iteration and writes depth PFMs and PNG pictures.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import sys
import time
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax import geometry, samplers, viz
from ds_pmnet_jax.data import io, synthetic


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Settings of the demo. Lengths in pixels; t is normalised inverse depth."""

    seed: int = 0
    height: int = 128
    width: int = 160
    num_views: int = 5
    m0: int = 48               # stratified initial hypotheses
    iterations: int = 6        # propagation + perturbation rounds after the initialisation
    m2: int = 8                # perturbation hypotheses per round
    perturbation_range: float = 2.0  # eps of the perturbation range mu +- eps * sigma_t
    ring_dilations: tuple = (1, 3, 6)
    window: int = 7            # ZNCC window (odd)

    RENAMED: ClassVar[dict] = {"eps": "perturbation_range"}  # old names, still accepted as flags


def _box_mean(x: jax.Array, window: int) -> jax.Array:
    """Mean over a ``window x window`` box of the last two axes (edge-normalised)."""
    dims = (1,) * (x.ndim - 2) + (window, window)
    total = jax.lax.reduce_window(x, 0.0, jax.lax.add, dims, (1,) * x.ndim, "SAME")
    # The tap count is a static numpy constant: a reduce_window over ones would be
    # constant-folded by XLA, which is very slow at compile time.
    r = window // 2
    counts = [np.minimum(np.arange(n) + r, n - 1) - np.maximum(np.arange(n) - r, 0) + 1 for n in x.shape[-2:]]
    return total / jnp.asarray(np.outer(*counts), x.dtype)


def zncc_cost(ref: jax.Array, src: jax.Array, K: jax.Array, E: jax.Array, t: jax.Array,
              depth_range: jax.Array, window: int) -> jax.Array:
    """Matching cost of every hypothesis.

    Args:
      ref: ``[B, H, W]`` grey reference; src: ``[B, S, H, W]`` grey sources.
      K: ``[B, V, 3, 3]``, E: ``[B, V, 4, 4]`` (view 0 = reference).
      t: ``[B, D, H, W]`` hypotheses in normalised inverse depth; depth_range: ``[B, 2]``.

    Returns:
      ``[B, D, H, W]`` cost ``1 - ZNCC`` averaged over valid sources (2 where none is valid).
    """
    dmin, dmax = depth_range[:, 0, None, None, None], depth_range[:, 1, None, None, None]
    depth = geometry.t_to_depth(t, dmin, dmax)
    r = ref[:, None]
    r_mean = _box_mean(r, window)
    r_std = jnp.sqrt(jnp.maximum(_box_mean(r * r, window) - r_mean**2, 1e-6))
    total = jnp.zeros_like(t)
    count = jnp.zeros_like(t)
    for i in range(src.shape[1]):
        warped, valid = geometry.warp_features(src[:, i, ..., None], depth, K[:, 0], E[:, 0], K[:, i + 1], E[:, i + 1])
        w = warped[..., 0]
        w_mean = _box_mean(w, window)
        w_std = jnp.sqrt(jnp.maximum(_box_mean(w * w, window) - w_mean**2, 1e-6))
        zncc = (_box_mean(w * r, window) - w_mean * r_mean) / (w_std * r_std)
        total = total + jnp.where(valid, 1.0 - zncc, 0.0)
        count = count + valid
    return jnp.where(count > 0, total / jnp.maximum(count, 1.0), 2.0)


@functools.partial(jax.jit, static_argnames=("config",))
def patchmatch(key: jax.Array, ref, src, K, E, depth_range, config: DemoConfig):
    """Run the whole demo PatchMatch; returns ``t`` estimates ``[iterations + 1, B, H, W]``."""
    batch, height, width = ref.shape
    cost_fn = functools.partial(zncc_cost, ref, src, K, E, depth_range=depth_range, window=config.window)

    def best(t):
        cost = cost_fn(t)
        idx = jnp.argmin(cost, axis=1)
        return jnp.take_along_axis(t, idx[:, None], axis=1)[:, 0]

    t = best(samplers.stratified_init(key, (batch, height, width), config.m0))
    offsets = jnp.asarray(samplers.ring_offsets(config.ring_dilations))[None, :, None, None, :]
    sigma = jnp.full_like(t, 1.0 / config.m0)
    history = [t]
    for _ in range(config.iterations):
        hyps = jnp.concatenate([
            t[:, None],
            samplers.flow_gather(t, offsets),
            samplers.laplace_perturbation(t, sigma, config.perturbation_range, config.m2),
        ], axis=1)
        t = best(hyps)
        sigma = sigma * 0.5
        history.append(t)
    return jnp.stack(history)


def run(config: DemoConfig, out_dir: str | pathlib.Path | None = None, *, log=print) -> dict:
    """Render the scene, run the demo, print and return the per-iteration errors."""
    t0 = time.perf_counter()
    scene = synthetic.make_scene(synthetic.SceneConfig(height=config.height, width=config.width,
                                                       num_views=config.num_views, seed=config.seed))
    ref_id = 0
    src_ids = [s for s, _ in dict(scene.pairs)[ref_id]][: config.num_views - 1]
    views = [ref_id] + src_ids
    grey = scene.images.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) / 255.0
    K = jnp.asarray(scene.K[views][None], jnp.float32)
    E = jnp.asarray(scene.E[views][None], jnp.float32)
    depth_range = jnp.asarray([scene.depth_range], jnp.float32)
    log(f"scene: seed {config.seed}, {config.width}x{config.height}, views {views}, "
        f"depth range {scene.depth_range[0]:.3f}-{scene.depth_range[1]:.3f} ({time.perf_counter() - t0:.1f} s)")
    t1 = time.perf_counter()
    history = patchmatch(jax.random.key(config.seed), jnp.asarray(grey[views[0]][None]),
                         jnp.asarray(grey[views[1:]][None]), K, E, depth_range, config)
    history = np.asarray(jax.block_until_ready(history))[:, 0]
    log(f"PatchMatch: {config.iterations} iterations in {time.perf_counter() - t1:.1f} s (compile included)")
    gt = scene.depths[ref_id]
    valid = gt > 0
    dmin, dmax = scene.depth_range
    rows = []
    log("iteration  MAE      median AE  within 1% of depth")
    for k, t in enumerate(history):
        depth = geometry.t_to_depth(t.astype(np.float64), dmin, dmax)
        err = np.abs(depth - gt)[valid]
        rel = err / gt[valid]
        rows.append({"iteration": k, "mae": float(err.mean()), "median": float(np.median(err)),
                     "within_1pct": float((rel < 0.01).mean())})
        log(f"{k:9d}  {rows[-1]['mae']:.4f}   {rows[-1]['median']:.4f}     {100 * rows[-1]['within_1pct']:5.1f} %")
    final = geometry.t_to_depth(history[-1].astype(np.float64), dmin, dmax).astype(np.float32)
    if out_dir is not None:
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        io.write_pfm(out / "depth.pfm", final)
        io.write_pfm(out / "depth_gt.pfm", gt)
        viz.save_png(out / "depth.png", viz.colorize_depth(final, dmin, dmax))
        viz.save_png(out / "depth_gt.png", viz.colorize_depth(gt, dmin, dmax))
        viz.save_png(out / "error.png", viz.colorize_error(final - gt, 0.05 * float(np.median(gt[valid])), valid=valid))
        viz.save_png(out / "reference.png", scene.images[ref_id])
        log(f"wrote {out}/depth.pfm, depth.png, depth_gt.png, error.png, reference.png")
    return {"rows": rows, "depth": final, "gt": gt}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/demo", help="output folder (default: outputs/demo)")
    old_names = {new: old for old, new in DemoConfig.RENAMED.items()}
    for field in dataclasses.fields(DemoConfig):
        if field.type in ("int", "float", int, float):
            flags = [f"--{name.replace('_', '-')}" for name in (field.name, old_names.get(field.name)) if name]
            parser.add_argument(*flags, dest=field.name, type=type(field.default), default=field.default)
    args = parser.parse_args(argv)
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(DemoConfig) if hasattr(args, f.name)}
    run(DemoConfig(**values), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
