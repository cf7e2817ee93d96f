"""PatchmatchNet (paper version) on DTU, the official evaluation setting.

5 views (the reference and its 4 best pair.txt sources), the native image size (800 x 600 for
``../shared/data/dtu_scan24``), and the official DTU fusion of eval.py at c6d2dce: every (10)
pair.txt source checked, reprojection error < 1 px, relative depth error < 0.01, at least 3
consistent sources, photometric confidence > 0.8, no object mask. Depth metrics (where
``depth_gt/`` exists) at 2, 4 and 8 mm.

    python -m ds_pmnet_jax.convert ../shared/reference/patchmatchnet/model_000007.ckpt ckpt/pmnet_paper
    python evaluate.py --config configs/patchmatchnet_dtu_eval.py --checkpoint ckpt/pmnet_paper \\
        --scene ../shared/data/dtu_scan24 --out outputs/dtu_scan24
"""

from ds_pmnet_jax.evaluate import EvalConfig
from ds_pmnet_jax.fusion import PRESETS
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig


def get_config() -> EvalConfig:
    return EvalConfig(
        model=PatchmatchNetConfig(),  # the paper's DTU settings (eval.sh)
        num_views=5,
        height=None,  # native size
        width=None,
        fusion=PRESETS["dtu"],  # FusionConfig(1.0, 0.01, 3, 0.8, 10): overridable as fusion.<field>=...
        seed=0,
        abs_thresholds=(2.0, 4.0, 8.0),
    )
