"""The main job in one command: the shipped, trained DS-PMNet on a scene the package renders
itself, scored against that scene's exact depth.

    python -m ds_pmnet_jax.quickstart                      # pretrained:ds_pmnet, scene seed 0
    python -m ds_pmnet_jax.quickstart --checkpoint pretrained:patchmatchnet --seed 3

The scene (``data.synthetic``: slanted planes, boxes and spheres, rich and weak textures,
exposure changes) is rendered with the testbed rig of ``configs/synthetic_testbed.py`` (a 30
degree field of view, cameras 10 degrees apart), with exact ray-cast depth. The model sees the
reference and its 4 best sources. Printed: AbsRel, delta < 1.25 and the share of pixels within
1 % and 5 % of the exact depth, beside a constant prior (the middle of the depth range in
inverse depth, t = 0.5), which uses no ground truth. Written to ``--out``: the depth map (PFM)
and pictures of the reference, the depth, the exact depth and the error.

The shipped weights were fine-tuned on real indoor frames, not on these scenes: this shows
the model running end to end; the README's tables give its accuracy on held-out real frames.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

from ds_pmnet_jax import checkpoints, geometry, inference, metrics, runtime, viz
from ds_pmnet_jax.data import io, synthetic

METRIC_ARGS = dict(rel_thresholds=(0.01, 0.05), delta_thresholds=(1.25,))
# The testbed rig (configs/synthetic_testbed.py); the size is a multiple of 8.
SCENE = dict(height=192, width=256, num_views=5, fov_x_deg=30.0, camera_distance=4.0, view_spacing_deg=10.0,
             exposure_jitter=0.25)


def _row(name: str, m: dict) -> str:
    return (f"| {name} | {m['absrel']:.4f} | {m['delta<1.25']:.1f} | {m['rel<0.05']:.1f} | "
            f"{m['rel<0.01']:.1f} |")


def run(checkpoint: str = "pretrained:ds_pmnet", seed: int = 0, out_dir=None, *, log=print,
        program_dir=None) -> dict:
    """Render scene ``seed``, run the model of ``checkpoint`` on it, print and return the metrics.

    ``program_dir``: where the traced forward is kept for the next run
    (``inference.make_predict_fn``; ``main`` passes ``runtime.program_cache_dir()``).

    Returns ``{"model": metrics, "prior": metrics, "depth": [H, W], "gt": [H, W]}`` (metrics
    of ``metrics.depth_metrics``; depths in the scene's units).
    """
    t0 = time.perf_counter()
    scene = synthetic.make_scene(synthetic.SceneConfig(seed=seed, **SCENE))
    sample = synthetic.reference_sample(scene, 0, SCENE["num_views"])
    dmin, dmax = scene.depth_range
    log(f"scene {seed}: {SCENE['width']}x{SCENE['height']}, reference 0 with sources {list(sample['view_ids'][1:])}, "
        f"depth range {dmin:.3f}-{dmax:.3f} ({time.perf_counter() - t0:.1f} s)")
    variables, model_config = checkpoints.load_variables(checkpoints.resolve(checkpoint))
    predict = inference.make_predict_fn(model_config, program_dir=program_dir)
    batch = [sample[k][None] for k in ("images", "K", "E", "depth_range")]
    log(f"{checkpoint} ({type(model_config).__name__}): compiling (or reading a compiled program back) and running...")
    t1 = time.perf_counter()
    out = predict(variables, *batch, jax.random.key(seed))
    depth = np.asarray(jax.block_until_ready(out["depth"])[0], np.float64)
    log(f"done in {time.perf_counter() - t1:.1f} s (compilation included)")
    gt = scene.depths[0].astype(np.float64)
    prior = np.full_like(gt, geometry.t_to_depth(0.5, dmin, dmax))
    result = {"model": metrics.depth_metrics(depth, gt, **METRIC_ARGS),
              "prior": metrics.depth_metrics(prior, gt, **METRIC_ARGS), "depth": depth, "gt": gt}
    log("\n| depth from | AbsRel | δ<1.25 % | % within 5 % | % within 1 % |\n|---|---|---|---|---|")
    log(_row(checkpoint, result["model"]))
    log(_row("constant prior (t = 0.5)", result["prior"]))
    if out_dir is not None:
        out_path = pathlib.Path(out_dir)
        io.check_output_folder(out_path, "--out")
        out_path.mkdir(parents=True, exist_ok=True)
        valid = gt > 0
        io.write_pfm(out_path / "depth.pfm", depth.astype(np.float32))
        viz.save_png(out_path / "reference.png", scene.images[0])
        viz.save_png(out_path / "depth.png", viz.colorize_depth(depth, dmin, dmax))
        viz.save_png(out_path / "depth_gt.png", viz.colorize_depth(gt, dmin, dmax))
        viz.save_png(out_path / "error.png", viz.colorize_error(depth - gt, 0.05 * float(np.median(gt[valid])),
                                                                valid=valid))
        log(f"\nwrote {out_path}/depth.pfm, reference.png, depth.png, depth_gt.png, error.png")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="pretrained:ds_pmnet",
                        help="an export, a training workdir, or pretrained:NAME "
                             f"({', '.join(checkpoints.pretrained_names())})")
    parser.add_argument("--seed", type=int, default=0, help="the scene (and the initialisation key)")
    parser.add_argument("--out", default="outputs/quickstart", help="output folder (default: outputs/quickstart)")
    runtime.add_compilation_cache_argument(parser)
    args = parser.parse_args(argv)
    runtime.enable_compilation_cache(args.compilation_cache)
    try:
        run(args.checkpoint, args.seed, args.out, program_dir=runtime.program_cache_dir())
    except (ValueError, FileNotFoundError) as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
