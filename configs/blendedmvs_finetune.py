"""DS-PMNet fine-tuned on BlendedMVS from a DTU run (paper §Implementation, docs/design.md §7).

10 epochs, learning rate 2e-4, 576 x 768 (the low-res release's native size), N = 6 views,
batch 1, starting from the params and batch_stats of a DTU training workdir (its latest
checkpoint; ``train.init_from``). **[default]** The paper gives no decay and no matcher rate
for the fine-tune: the rate stays constant, and the matcher starts at 2e-6, keeping the DTU
recipe's matcher/network ratio of 1/100.

    python train.py --config configs/blendedmvs_finetune.py --workdir runs/blendedmvs \\
        train.init_from=runs/dtu data.root=/data/BlendedMVS \\
        data.train_list=/data/BlendedMVS/training_list.txt data.val_list=/data/BlendedMVS/validation_list.txt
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


def get_config() -> ExperimentConfig:
    return ExperimentConfig(
        model=DSPMNetConfig(),
        data=DataConfig(
            kind="blendedmvs",
            root="data/BlendedMVS",
            train_list="data/BlendedMVS/training_list.txt",
            val_list="data/BlendedMVS/validation_list.txt",
            num_views=6,
            height=576,
            width=768,
            num_workers=4,
        ),
        optim=OptimConfig(batch_size=1, learning_rate=2e-4, matcher_learning_rate=2e-6, epochs=10,
                          decay_epochs=(), decay_factor=1.0),
        loss=LossConfig(lambda_depth=1.0, lambda_nll=1.0),
        checkpoint=CheckpointConfig(every_steps=2000, keep=3, keep_best=True, best_metric="val/mae"),
        val=ValConfig(every_steps=5000, num_samples=200, picture_every_steps=2000),
        train=TrainConfig(num_steps=0, log_every_steps=50, init_from="runs/dtu"),
        seed=0,
    )
