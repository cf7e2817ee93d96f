"""Table 3 ablation on synthetic data, +P_theta: learned plane-flow propagation, uniform perturbation.

configs/synthetic_cpu.py with only ``model.propagation=plane_flow`` and ``model.perturbation=uniform``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_plane_indicator.py --workdir runs/ablation_plane_indicator
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_cpu.py"),
                       ["model.propagation=plane_flow", "model.perturbation=uniform"])
