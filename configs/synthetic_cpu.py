"""DS-PMNet on procedural synthetic scenes, sized for a small CPU (the default quick run).

8 training scenes + 2 validation scenes of 5 views at 128 x 160 are generated into
``WORKDIR/data`` on the first launch; every view is a reference, with its 2 best sources
(3 views): 40 training samples, 20 steps per epoch at batch 2, 12 epochs: 240 steps.
Validation (of the initial parameters too), pictures and a checkpoint every 40 steps.

**[CPU recipe, not the paper's]** Adam at 1e-3 for every parameter, the matcher included, x0.2
at epochs 8 and 11. The DTU recipe (configs/dtu.py: matcher at 1e-5, x0.2 at epochs 5, 9, 13)
assumes ~100k steps; squeezed into a few hundred it freezes the matcher (the runs that showed
it are in the README's "Training" section).

Budget: sized for a 2-core CPU (the README's "Training" section gives the measured step and
run times).
For a shorter run use fewer scenes (``data.synthetic.num_train_scenes``) or a hard step budget
(``train.num_steps``; the decays stay at their epochs).

    python train.py --config configs/synthetic_cpu.py --workdir runs/synthetic_cpu
    python train.py --config configs/synthetic_cpu.py --workdir /tmp/x train.num_steps=20   # smoke run
"""

from ds_pmnet_jax.experiment import (
    CheckpointConfig,
    DataConfig,
    ExperimentConfig,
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
            synthetic=SyntheticConfig(num_train_scenes=8, num_val_scenes=2, seed=0, height=128, width=160,
                                      num_views=5),
        ),
        optim=OptimConfig(batch_size=2, learning_rate=1e-3, matcher_learning_rate=1e-3, epochs=12,
                          decay_epochs=(8, 11), decay_factor=0.2),
        checkpoint=CheckpointConfig(every_steps=40, keep=3, keep_best=True, best_metric="val/mae"),
        val=ValConfig(every_steps=40, picture_every_steps=40, rel_thresholds=(0.01, 0.02, 0.05)),
        train=TrainConfig(num_steps=0, log_every_steps=10),  # 0: the 12 epochs decide
        seed=0,
    )
