"""Table 3 ablation on the synthetic testbed, +M_theta: fixed ring propagation, Laplace-mixture perturbation (eq. 6).

configs/synthetic_testbed.py with only ``model.propagation=fixed`` and ``model.perturbation=laplace``
set; the four ablation configs differ in nothing else.

    python train.py --config configs/ablation_matcher.py --workdir runs/ablation_matcher_seed0 \
        data.root=runs/testbed_data train.init_from=ckpt/pmnet_paper seed=0
"""

import pathlib

from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.experiment import ExperimentConfig


def get_config() -> ExperimentConfig:
    return load_config(pathlib.Path(__file__).with_name("synthetic_testbed.py"),
                       ["model.propagation=fixed", "model.perturbation=laplace"])
