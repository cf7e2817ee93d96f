"""The experiment configs in configs/: each loads, round-trips through JSON, takes overrides;
the four ablation configs differ only in the two sampler switches; dtu.py and
blendedmvs_finetune.py hold the paper's numbers (docs/design.md §7)."""

import dataclasses
import itertools

import numpy as np
import pytest
from conftest import REPO_ROOT

from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax import training
from ds_pmnet_jax.experiment import ExperimentConfig
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig

CONFIGS = REPO_ROOT / "configs"
EXPERIMENTS = ["dtu", "blendedmvs_finetune", "synthetic_cpu", "ablation_baseline", "ablation_plane_indicator",
               "ablation_matcher", "ablation_full"]
ABLATIONS = {  # Table 3: name -> (propagation, perturbation)
    "ablation_baseline": ("fixed", "uniform"),
    "ablation_plane_indicator": ("plane_flow", "uniform"),
    "ablation_matcher": ("fixed", "laplace"),
    "ablation_full": ("plane_flow", "laplace"),
}


def _load(name, overrides=()):
    return config_lib.load_config(CONFIGS / f"{name}.py", overrides)


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_config_loads_round_trips_and_documents_its_launch(name, tmp_path):
    cfg = _load(name)
    assert isinstance(cfg, ExperimentConfig)
    hash(cfg)  # frozen all the way down
    config_lib.save_json(cfg, tmp_path / "config.json")
    assert config_lib.load_json(tmp_path / "config.json") == cfg
    source = (CONFIGS / f"{name}.py").read_text()
    assert f"python train.py --config configs/{name}.py --workdir" in source


def test_every_config_file_in_the_folder_loads():
    for path in sorted(CONFIGS.glob("*.py")):
        assert config_lib.load_config(path) is not None, path


def test_overrides_apply_and_are_checked():
    cfg = _load("synthetic_cpu", ["optim.learning_rate=5e-4", "model.propagation=fixed", "data.num_views=4",
                                  "model.perturbation_range=(0, 3, 2, 1)", "train.num_steps=20", "data.height=64",
                                  "data.width=80"])
    assert cfg.optim.learning_rate == 5e-4 and cfg.model.propagation == "fixed" and cfg.data.num_views == 4
    assert cfg.model.perturbation_range == (0.0, 3.0, 2.0, 1.0) and cfg.train.num_steps == 20
    assert (cfg.data.height, cfg.data.width) == (64, 80)
    base = _load("synthetic_cpu")
    assert dataclasses.replace(cfg.model, propagation="plane_flow",
                               perturbation_range=base.model.perturbation_range) == base.model
    with pytest.raises(ValueError, match="unknown key 'optim.lr'"):
        _load("synthetic_cpu", ["optim.lr=1"])
    with pytest.raises(ValueError, match="propagation"):
        _load("synthetic_cpu", ["model.propagation=learned"])
    with pytest.raises(ValueError, match="kind"):
        _load("synthetic_cpu", ["data.kind=imagenet"])
    with pytest.raises(ValueError, match="best_mode"):
        _load("synthetic_cpu", ["checkpoint.best_mode=median"])


def test_overrides_with_a_renamed_fields_old_name_set_the_new_field():
    base = _load("synthetic_cpu")
    old = _load("synthetic_cpu", ["model.eps=(0, 3, 2, 1)", "optim.eps=1e-3"])
    assert old == _load("synthetic_cpu", ["model.perturbation_range=(0, 3, 2, 1)", "optim.adam_eps=1e-3"])
    assert old.model.perturbation_range == (0.0, 3.0, 2.0, 1.0) and old.optim.adam_eps == 1e-3
    assert base.model.perturbation_range == (0.0, 2.0, 2.0, 1.0) and base.optim.adam_eps == 1e-8
    with pytest.raises(ValueError, match="both 'eps' and 'perturbation_range' are given.*'perturbation_range' only"):
        _load("synthetic_cpu", ["model.eps=(0, 3, 2, 1)", "model.perturbation_range=(0, 3, 2, 1)"])
    with pytest.raises(ValueError, match="optim.*both 'eps' and 'adam_eps'"):
        _load("synthetic_cpu", ["optim.adam_eps=1e-3", "optim.eps=1e-3"])


def test_ablation_configs_differ_only_in_the_two_sampler_switches():
    flat = {name: _flatten(config_lib.to_dict(_load(name))) for name in ABLATIONS}
    for a, b in itertools.combinations(ABLATIONS, 2):
        differing = {k for k in flat[a] if flat[a][k] != flat[b][k]}
        assert differing and differing <= {"model.propagation", "model.perturbation"}, (a, b, differing)
    for name, (propagation, perturbation) in ABLATIONS.items():
        assert (flat[name]["model.propagation"], flat[name]["model.perturbation"]) == (propagation, perturbation)
    assert set(ABLATIONS.values()) == set(itertools.product(("plane_flow", "fixed"), ("laplace", "uniform")))
    assert _load("ablation_full") == _load("synthetic_testbed")


def test_dtu_config_has_the_papers_recipe():
    cfg = _load("dtu")
    assert cfg.model == DSPMNetConfig()  # m0 48, perturbation ranges {-, 2, 2, 1}, plane flow + Laplace
    assert (cfg.model.propagation, cfg.model.perturbation) == ("plane_flow", "laplace")
    assert cfg.model.perturbation_range[1:] == (2.0, 2.0, 1.0) and cfg.model.m0 == 48
    o = cfg.optim
    assert (o.learning_rate, o.matcher_learning_rate, o.epochs, o.decay_epochs, o.decay_factor, o.batch_size) == \
        (1e-3, 1e-5, 16, (5, 9, 13), 0.2, 2)
    assert (cfg.data.kind, cfg.data.height, cfg.data.width, cfg.data.num_views) == ("dtu", 512, 640, 6)
    assert (cfg.loss.lambda_depth, cfg.loss.lambda_nll) == (1.0, 1.0)
    assert cfg.train.num_steps == 0  # the epochs decide
    # The rate per epoch: 1e-3, x0.2 at 5, 9 and 13, for both partitions.
    spe = 1000
    for lr in (o.learning_rate, o.matcher_learning_rate):
        sched = training.piecewise_schedule(lr, spe, o.decay_epochs, o.decay_factor)
        got = [float(sched(e * spe)) for e in range(16)]
        want = [lr * 0.2 ** sum(e >= d for d in (5, 9, 13)) for e in range(16)]
        np.testing.assert_allclose(got, want, rtol=1e-6)


def test_blendedmvs_finetune_config():
    cfg = _load("blendedmvs_finetune")
    assert (cfg.optim.epochs, cfg.optim.learning_rate, cfg.optim.batch_size) == (10, 2e-4, 1)
    assert (cfg.data.kind, cfg.data.height, cfg.data.width, cfg.data.num_views) == ("blendedmvs", 576, 768, 6)
    assert cfg.train.init_from  # starts from a DTU checkpoint
    assert cfg.model == _load("dtu").model


def test_synthetic_cpu_is_small():
    cfg = _load("synthetic_cpu")
    syn = cfg.data.synthetic
    assert cfg.data.kind == "synthetic" and 3 <= cfg.data.num_views <= 5 <= syn.num_views
    assert syn.height * syn.width <= 128 * 160 and syn.height % 8 == syn.width % 8 == 0
    # 8 scenes x 5 references / batch 2 = 20 steps per epoch, 12 epochs: the whole schedule in 240 steps.
    samples = syn.num_train_scenes * syn.num_views
    assert cfg.train.num_steps == 0 and cfg.optim.epochs * (samples // cfg.optim.batch_size) == 240
    # The CPU recipe: one rate for every parameter (the paper's matcher rate would freeze it here).
    assert cfg.optim.matcher_learning_rate == cfg.optim.learning_rate == 1e-3
    assert cfg.optim.decay_epochs == (8, 11) and cfg.optim.decay_factor == 0.2
