"""The whole-scene PatchmatchNet acceptance check: DTU scan24's 49 views against the official fused cloud.

    python benchmarks/bench_dtu_fused_cloud.py [--out DIR] [--keep]

Runs ``evaluate.py`` with the converted paper weights (``configs/patchmatchnet_dtu_eval.py``: 800x600,
5 views, the official DTU fusion with all 10 pair.txt sources, photo 0.8, 3 consistent) and the
official run's own random draws (``draws=official_eval``) on all 49 views of
``../shared/data/dtu_scan24``, then compares with ``../shared/reference/patchmatchnet``:

- the fused point count against the official full cloud's (``summary_stats.json``);
- the 1.5 mm voxel IoU against the official (voxel-downsampled) ``scan24_fused.ply``;
- every view's geometric, photometric and final mask fractions against the official ones.

It prints the figures, the wall time of ``evaluate.py`` and the CPU, and exits 1 when a figure
is outside the issue's tolerances (point count within 0.5 %, IoU >= 0.98, mask fractions within
0.002, the mean final fraction within 0.001). The test suite checks three views' masks
(``tests/test_evaluate.py::test_dtu_scan24_fusion_masks_match_the_official_run``); this script is
the 49-view run, which takes several minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
REFERENCE = SHARED / "reference" / "patchmatchnet"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="output folder (default: a temporary one, removed afterwards)")
    p.add_argument("--keep", action="store_true", help="keep the temporary output folder")
    args = p.parse_args(argv)

    from ds_pmnet_jax import convert, evaluate, fusion, runtime

    scene = SHARED / "data" / "dtu_scan24"
    for path in (scene, REFERENCE / "model_000007.ckpt", REFERENCE / "scan24_fused.ply"):
        if not path.exists():
            print(f"{path}: missing (../shared must be beside the repository)", file=sys.stderr)
            return 2
    stats = json.loads((REFERENCE / "summary_stats.json").read_text())["fusion_49_views_800x600"]
    root = pathlib.Path(args.out) if args.out else pathlib.Path(tempfile.mkdtemp(prefix="dtu_fused_"))
    print(f"CPU: {runtime.cpu_description()}; output in {root}", flush=True)
    try:
        ckpt = root / "ckpt"
        if not (ckpt / "variables").exists() and convert.main([str(REFERENCE / "model_000007.ckpt"), str(ckpt)]):
            return 2
        start = time.perf_counter()
        rc = evaluate.main(["--config", str(REPO_ROOT / "configs" / "patchmatchnet_dtu_eval.py"),
                            "--checkpoint", str(ckpt), "--scene", str(scene), "--out", str(root / "out"),
                            "--overwrite", "draws=official_eval"])
        elapsed = time.perf_counter() - start
        if rc != 0:
            print(f"evaluate.py exited {rc}", file=sys.stderr)
            return 1
        report = json.loads((root / "out" / "dtu_scan24" / "report.json").read_text())
        points, _ = fusion.read_ply(root / "out" / "dtu_scan24" / "fused.ply")
        official_points, _ = fusion.read_ply(REFERENCE / "scan24_fused.ply")
        iou = fusion.voxel_iou(points, official_points, 1.5)
        ratio = len(points) / stats["fused_points_full"]
        forward = np.asarray(list(report["forward_seconds"].values()))
        checks = [(f"views inferred: {len(report['inferred'])} of 49, failures {len(report['failures'])}",
                   len(report["inferred"]) == 49 and not report["failures"]),
                  (f"points: {len(points):,} against the official {stats['fused_points_full']:,} "
                   f"({100 * (ratio - 1):+.3f} %; tolerance 0.5 %)", abs(ratio - 1) <= 0.005),
                  (f"1.5 mm voxel IoU with the official cloud: {iou:.4f} (tolerance >= 0.98)", iou >= 0.98)]
        per_view = report["fusion_per_view"]
        for k in ("geo", "photo", "final"):
            d = np.abs([per_view[str(e["view"])][k] - e[k] for e in stats["per_view_mask_fraction"]])
            checks.append((f"per-view {k} mask fraction: max |ours - official| {d.max():.4f} (tolerance 0.002)",
                           d.max() <= 0.002))
        mean_final = np.mean([per_view[str(e["view"])]["final"] for e in stats["per_view_mask_fraction"]])
        checks.append((f"mean final mask fraction: {mean_final:.4f} against {stats['mean_final_mask_fraction']:.4f} "
                       "(tolerance 0.001)", abs(mean_final - stats["mean_final_mask_fraction"]) <= 1e-3))
        print(f"\nevaluate.py: {elapsed:.0f} s (forward median {np.median(forward):.2f} s, "
              f"fusion {report['fusion_s']:.0f} s)")
        for line, ok in checks:
            print(f"{'ok  ' if ok else 'FAIL'} {line}")
        return 0 if all(ok for _, ok in checks) else 1
    finally:
        if not args.out and not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
