"""Table 3 ablation on the synthetic testbed, +P_theta: learned plane-flow propagation, uniform perturbation.

configs/synthetic_testbed.py with only ``model.propagation=plane_flow`` and ``model.perturbation=uniform``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_plane_indicator.py --workdir runs/ablation_plane_indicator_seed0 \
        data.root=runs/testbed_data train.init_from=ckpt/pmnet_paper seed=0
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_testbed.py"),
                       ["model.propagation=plane_flow", "model.perturbation=uniform"])
