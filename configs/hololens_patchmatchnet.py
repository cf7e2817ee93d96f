"""Training: our PatchmatchNet port fine-tuned exactly as configs/hololens_finetune.py fine-tunes
DS-PMNet (the same frames, split, size, recipe, budget and seed), for the paper's comparison.

The same warm start: the official DTU-trained feature trunk only (``train.init_modules``); the
PatchMatch stages and the refinement start at their initial values. The loss is PatchmatchNet's
own (smooth L1 over every iteration's depth and the refined depth), in the same depth-range
units.

    python -m ds_pmnet_jax.convert ../shared/reference/patchmatchnet/model_000007.ckpt ckpt/pmnet_paper
    python train.py --config configs/hololens_patchmatchnet.py --workdir runs/hololens_pmnet \\
        train.init_from=ckpt/pmnet_paper
"""

import dataclasses
import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig


def get_config() -> ExperimentConfig:
    cfg = load_config(pathlib.Path(__file__).with_name("hololens_finetune.py"))
    return dataclasses.replace(cfg, model=PatchmatchNetConfig(),
                               train=dataclasses.replace(cfg.train, init_modules=("feature",)))
