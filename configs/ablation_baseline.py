"""Table 3 ablation on synthetic data, the baseline: Gipuma-style fixed sampling, i.e. the fixed ring propagation
and uniform perturbation.

configs/synthetic_cpu.py with only ``model.propagation=fixed`` and ``model.perturbation=uniform``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_baseline.py --workdir runs/ablation_baseline
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_cpu.py"),
                       ["model.propagation=fixed", "model.perturbation=uniform"])
