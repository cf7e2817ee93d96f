"""Table 3 ablation on synthetic data, both: plane-flow propagation and Laplace-mixture perturbation (the full
DS-PMNet, the same as configs/synthetic_cpu.py).

configs/synthetic_cpu.py with only ``model.propagation=plane_flow`` and ``model.perturbation=laplace``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_full.py --workdir runs/ablation_full
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_cpu.py"),
                       ["model.propagation=plane_flow", "model.perturbation=laplace"])
