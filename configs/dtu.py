"""DS-PMNet on DTU, the paper's training recipe (docs/design.md §7).

Adam, learning rate 1e-3 (the probabilistic matcher's 1e-5, decayed alike), x0.2 at epochs 5, 9
and 13, 16 epochs, 512 x 640 images, N = 6 views (the reference and its 5 best pair.txt
sources), batch 2, every lighting (seven samples per view), L = 1 * L_depth + 1 * L_NLL. The
model is ``DSPMNetConfig()``: m0 = 48, perturbation ranges {-, 2, 2, 1}, plane-flow
propagation and the Laplace-mixture perturbation.

Data: the MVSNet/PatchmatchNet DTU training folder (``Cameras/``, ``Rectified/``,
``Depths_raw/`` or ``Depths/``) and the MVSNet scan lists (``lists/dtu/train.txt``,
``lists/dtu/val.txt``); pass their locations as overrides. MVSNet's ``Cameras/`` end in
``425 2.5`` (DEPTH_MIN DEPTH_INTERVAL, 192 planes: 425 to 902.5), hence
``depth_line="min_interval"``; with PatchmatchNet's ``Cameras_1/`` (DEPTH_MIN DEPTH_MAX) add
``data.dtu_cams_dir=Cameras_1 data.depth_line=min_max``.

    python train.py --config configs/dtu.py --workdir runs/dtu \\
        data.root=/data/dtu_training data.train_list=lists/dtu/train.txt data.val_list=lists/dtu/val.txt

On several hosts add ``--coordinator_address HOST:PORT --num_processes N --process_id I``
(the global batch of 2 is split over every device, so use at most 2 devices, or raise
``optim.batch_size`` and scale the rates yourself).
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
            kind="dtu",
            root="data/dtu_training",
            depth_line="min_interval",
            train_list="lists/dtu/train.txt",
            val_list="lists/dtu/val.txt",
            num_views=6,
            height=512,
            width=640,
            light_idx="all",
            val_light_idx=3,
            use_object_mask=True,
            num_workers=4,
        ),
        optim=OptimConfig(batch_size=2, learning_rate=1e-3, matcher_learning_rate=1e-5, epochs=16,
                          decay_epochs=(5, 9, 13), decay_factor=0.2),
        loss=LossConfig(lambda_depth=1.0, lambda_nll=1.0),
        checkpoint=CheckpointConfig(every_steps=2000, keep=3, keep_best=True, best_metric="val/mae"),
        val=ValConfig(every_steps=5000, num_samples=200, abs_thresholds=(2.0, 4.0, 8.0), picture_every_steps=2000),
        train=TrainConfig(num_steps=0, log_every_steps=50),
        seed=0,
    )
