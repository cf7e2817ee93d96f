"""Table 3 ablation on synthetic data, +M_theta: fixed ring propagation, Laplace-mixture perturbation (eq. 6).

configs/synthetic_cpu.py with only ``model.propagation=fixed`` and ``model.perturbation=laplace``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_matcher.py --workdir runs/ablation_matcher
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_cpu.py"),
                       ["model.propagation=fixed", "model.perturbation=laplace"])
