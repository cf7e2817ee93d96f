"""Training: DS-PMNet fine-tuned on real frames, ``../shared/data/dvmvs_hololens`` (84 frames of one
indoor scene, GT depth in mm, exposure changes between frames).

Split: frames 0-59 train (references and sources both), frames 65-83 validate; the gap of five
frames keeps the two parts from sharing views. Frames are resized from 536 x 360 to 264 x 176
for training (K updated); evaluate at the native size with ``evaluate.py``.

Start from the DTU-trained PatchmatchNet: its feature trunk (conv0-conv10, inner1-2,
output1-3) matches DS-PMNet's pyramid by name and shape, and ``train.init_from`` loads it
(printing what loaded and what did not); every other DS-PMNet layer starts at its initial value.

    python -m ds_pmnet_jax.convert ../shared/reference/patchmatchnet/model_000007.ckpt ckpt/pmnet_paper
    python train.py --config configs/hololens_finetune.py --workdir runs/hololens train.init_from=ckpt/pmnet_paper

Recipe: Adam at 1e-3 (the matcher too), batch 2, 3 views, x0.2 from epoch 20; 60 references
give 30 steps an epoch. L_depth in depth-range units (``loss.depth_units=range``): the
frames' ranges span 642-8746 mm, so an error is weighed by the range of its own frame.
"""

from ds_pmnet_jax.experiment import (
    CheckpointConfig,
    DataConfig,
    ExperimentConfig,
    LossConfig,
    OptimConfig,
    TrainConfig,
    ValConfig,
)
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig

HOLOLENS = "../shared/data/dvmvs_hololens"


def get_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=DSPMNetConfig(),
        data=DataConfig(kind="folder", root=HOLOLENS, train_view_ids="0-59", val_view_ids="65-83", num_views=3,
                        height=176, width=264, use_object_mask=False),
        optim=OptimConfig(batch_size=2, learning_rate=1e-3, matcher_learning_rate=1e-3, epochs=30,
                          decay_epochs=(20,), decay_factor=0.2),
        loss=LossConfig(depth_units="range"),
        checkpoint=CheckpointConfig(every_steps=60, keep=2, keep_best=True, best_metric="val/mae"),
        val=ValConfig(every_steps=150, picture_every_steps=150, rel_thresholds=(0.01, 0.02, 0.05)),
        train=TrainConfig(num_steps=0, log_every_steps=10),
        seed=0,
    )
