"""Training: DS-PMNet on the synthetic testbed, a rig on which the coarse search is well posed.

The scenes (``ds_pmnet_jax.data.synthetic``) are rendered at 96 x 128 with a 30 degree field of
view and cameras 10 degrees apart, so that a reference pixel's epipolar segment over the depth
range spans about the same fraction of the 1/8-scale image as on DTU at 800 x 600 (the
fraction is what the rig sets; the pixel count also scales with the resolution).
``tests/test_testbed.py`` measures both on this rig and on ``../shared/data/dtu_scan24``, prints
them, and asserts that the testbed's fraction lies within DTU's.

Content: 200 training scenes and 8 held-out validation scenes (another seed), 5 views each,
every view a reference with its 2 best sources (3 views): planes with slants up to 60 degrees,
boxes and spheres that occlude each other and a wall, multi-scale sinusoid and checker
textures, weakly textured objects, and per-view exposure changes of up to +-25 %.

The size is the CPU's budget: the fraction is set by the rig, not the size, and 96 x 128 lets the
Table 3 ablation (``configs/ablation_*.py``, four rows times three seeds) train on a 2-core CPU
in one sitting.

Recipe: the official PatchmatchNet feature trunk as the warm start (``train.init_from``, as for
the real frames), Adam at 1e-3 (the matcher included: the paper's 1e-5 matcher rate assumes
~100k steps) except the Plane Indicator at 1e-4 (``optim.plane_indicator_learning_rate``: at
1e-3 its flows moved away from the ring faster than they learned, and plane flow fell behind
the fixed ring; the README's ablation has both), batch 2, 200 steps (less than one epoch of the 1000
training samples, so no decay). The loss measures L_depth in depth-range units
(``loss.depth_units=range``), so its balance with the NLL does not depend on the scene unit.

    python -m ds_pmnet_jax.convert ../shared/reference/patchmatchnet/model_000007.ckpt ckpt/pmnet_paper
    python train.py --config configs/synthetic_testbed.py --workdir runs/testbed_full \
        data.root=runs/testbed_data train.init_from=ckpt/pmnet_paper
    python scripts/testbed_report.py runs/testbed_*     # with the constant and per-pixel priors
"""

from ds_pmnet_jax.experiment import (
    CheckpointConfig,
    DataConfig,
    ExperimentConfig,
    LossConfig,
    OptimConfig,
    SyntheticConfig,
    TrainConfig,
    ValConfig,
)
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=DSPMNetConfig(),
        data=DataConfig(
            kind="synthetic",
            num_views=3,
            synthetic=SyntheticConfig(num_train_scenes=200, num_val_scenes=8, seed=0, height=96, width=128,
                                      num_views=5, fov_x_deg=30.0, camera_distance=4.0, view_spacing_deg=10.0,
                                      exposure_jitter=0.25),
        ),
        optim=OptimConfig(batch_size=2, learning_rate=1e-3, matcher_learning_rate=1e-3,
                          plane_indicator_learning_rate=1e-4, epochs=1, decay_epochs=()),
        loss=LossConfig(depth_units="range"),
        checkpoint=CheckpointConfig(every_steps=50, keep=2, keep_best=True, best_metric="val/mae"),
        val=ValConfig(every_steps=100, picture_every_steps=100, rel_thresholds=(0.01, 0.02, 0.05)),
        train=TrainConfig(num_steps=200, log_every_steps=10),
        seed=0,
    )
