"""Tests of the config loader, dotted overrides and the JSON round trip."""

import dataclasses
import typing

import pytest

from ds_pmnet_jax import config as C


@dataclasses.dataclass(frozen=True)
class Inner:
    eps: tuple = (2.0, 2.0, 1.0)
    m0: int = 48
    squared: bool = True


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    lr: float = 1e-3
    inner: Inner = Inner()


def test_overrides_replace_values_with_type_checks():
    cfg = Outer()
    out = C.apply_override(cfg, "inner.m0=32")
    assert out.inner.m0 == 32 and cfg.inner.m0 == 48  # input unchanged
    assert C.apply_override(cfg, "lr=1").lr == 1.0 and isinstance(C.apply_override(cfg, "lr=1").lr, float)
    assert C.apply_override(cfg, "inner.eps=[3, 2, 1]").inner.eps == (3.0, 2.0, 1.0)
    assert C.apply_override(cfg, "name=hello").name == "hello"
    assert C.apply_override(cfg, "inner.squared=False").inner.squared is False
    with pytest.raises(ValueError, match="unknown key 'inner.nope'"):
        C.apply_override(cfg, "inner.nope=1")
    with pytest.raises(ValueError, match="expected int"):
        C.apply_override(cfg, "inner.m0=abc")
    with pytest.raises(ValueError, match="expected a bool"):
        C.apply_override(cfg, "inner.squared=1")
    with pytest.raises(ValueError, match="dotted.path=value"):
        C.apply_override(cfg, "lr")
    hash(out)  # frozen configs can be static jit arguments


def test_json_round_trip(tmp_path):
    cfg = C.apply_override(Outer(), "inner.eps=(1.0, 1.0, 1.0)")
    C.save_json(cfg, tmp_path / "c.json")
    assert C.load_json(tmp_path / "c.json") == cfg


def test_load_config_file(tmp_path):
    f = tmp_path / "cfg.py"
    f.write_text("import dataclasses\n"
                 "@dataclasses.dataclass(frozen=True)\n"
                 "class A:\n    x: int = 1\n    y: float = 2.0\n"
                 "def get_config():\n    return A()\n")
    cfg = C.load_config(f, ["x=5"])
    assert cfg.x == 5 and cfg.y == 2.0
    with pytest.raises(ValueError, match="not found"):
        C.load_config(tmp_path / "missing.py")
    (tmp_path / "bad.py").write_text("x = 1\n")
    with pytest.raises(ValueError, match="get_config"):
        C.load_config(tmp_path / "bad.py")


def test_overrides_of_one_section_are_applied_together():
    @dataclasses.dataclass(frozen=True)
    class Sized:
        height: object = 8
        width: object = 16

        def __post_init__(self):
            if (self.height is None) != (self.width is None):
                raise ValueError("give both height and width, or neither")

    cfg = C.apply_overrides(Sized(), ["height=None", "width=None"])
    assert cfg.height is None and cfg.width is None
    with pytest.raises(ValueError, match="give both"):
        C.apply_overrides(Sized(), ["height=None"])
    out = C.apply_overrides(Outer(), ["inner.m0=7", "inner.squared=False", "lr=0.5"])
    assert (out.inner.m0, out.inner.squared, out.lr) == (7, False, 0.5)


def test_a_scalar_where_a_tuple_is_expected_names_the_key_and_the_type():
    from ds_pmnet_jax.experiment import ExperimentConfig

    for item, key in (("model.groups=4", "model.groups"), ("optim.decay_epochs=5", "optim.decay_epochs")):
        with pytest.raises(ValueError, match=rf"^{key}: expected a tuple, e\.g\. \(.*\), got \d"):
            C.apply_overrides(ExperimentConfig(), [item])
    assert C.apply_overrides(ExperimentConfig(), ["optim.decay_epochs=(5,)"]).optim.decay_epochs == (5,)


# --------------------------------------------------------------------------------------------
# Renamed fields (issue #15 item 5): saved configs and overrides with the old names
# --------------------------------------------------------------------------------------------


def _with_old_names(tree: dict, section: str | None, renames: dict) -> dict:
    """A fresh ``to_dict`` tree as an older version wrote it: ``renames`` ``{new: old}`` applied
    to ``tree[section]`` (or to ``tree`` itself), keys kept in place."""
    out = dict(tree)
    target = out if section is None else dict(out[section])
    target = {renames.get(k, k): v for k, v in target.items()}
    if section is None:
        return target
    out[section] = target
    return out


def test_from_dict_reads_an_old_field_name_as_the_new_one_and_refuses_both():
    from ds_pmnet_jax.experiment import ExperimentConfig, OptimConfig
    from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig

    model = DSPMNetConfig(perturbation_range=(0.0, 3.0, 2.0, 1.0))
    old = _with_old_names(C.to_dict(model), None, {"perturbation_range": "eps"})
    assert "eps" in old and "perturbation_range" not in old
    assert C.from_dict(DSPMNetConfig, old) == model
    assert C.from_dict(DSPMNetConfig, old).perturbation_range == (0.0, 3.0, 2.0, 1.0)
    # A whole experiment (a training workdir's config.json): model.eps and optim.eps.
    cfg = ExperimentConfig(model=model, optim=OptimConfig(adam_eps=1e-3))
    tree = _with_old_names(_with_old_names(C.to_dict(cfg), "model", {"perturbation_range": "eps"}),
                           "optim", {"adam_eps": "eps"})
    assert tree["optim"]["eps"] == 1e-3 and "adam_eps" not in tree["optim"]
    back = C.from_dict(ExperimentConfig, tree)
    assert back == cfg and back.optim.adam_eps == 1e-3 and back.model.perturbation_range == (0.0, 3.0, 2.0, 1.0)
    # upgrade gives the current tree, key for key (what a comparison of saved settings needs) ...
    assert C.upgrade(tree) == C.to_dict(cfg) and C.flatten(C.upgrade(tree)) == C.flatten(C.to_dict(cfg))
    assert C.upgrade({"settings": [tree], "x": 1}) == {"settings": [C.to_dict(cfg)], "x": 1}
    assert tree["optim"]["eps"] == 1e-3  # the input is unchanged
    # ... and original_names goes back (for digests that must survive a rename).
    assert C.original_names(C.to_dict(cfg)) == tree
    # Both names: an error naming the class.
    both = dict(C.to_dict(model), eps=[0.0, 2.0, 2.0, 1.0])
    with pytest.raises(ValueError, match=r"^DSPMNetConfig: both 'eps' and 'perturbation_range' are given"):
        C.from_dict(DSPMNetConfig, both)
    with pytest.raises(ValueError, match=r"^OptimConfig: both 'eps' and 'adam_eps'"):
        C.from_dict(OptimConfig, dict(C.to_dict(OptimConfig()), eps=1e-3))
    with pytest.raises(ValueError, match="DSPMNetConfig: both"):
        C.upgrade({"model": both})
    # A section whose class no longer imports is left as it is.
    stale = {"__class__": "ds_pmnet_jax.nowhere.Gone", "eps": 1.0}
    assert C.upgrade(stale) == stale and C.original_names(stale) == stale


def test_overrides_accept_an_old_field_name():
    from ds_pmnet_jax.experiment import ExperimentConfig

    cfg = C.apply_overrides(ExperimentConfig(), ["model.eps=(0, 1, 1, 1)", "optim.eps=1e-4"])
    assert cfg.model.perturbation_range == (0.0, 1.0, 1.0, 1.0) and cfg.optim.adam_eps == 1e-4
    with pytest.raises(ValueError, match="model: both 'eps' and 'perturbation_range' are given"):
        C.apply_overrides(ExperimentConfig(), ["model.eps=(0, 1, 1, 1)", "model.perturbation_range=(0, 1, 1, 1)"])


def test_renamed_fields_may_not_reuse_a_current_field_name():
    @dataclasses.dataclass(frozen=True)
    class Clash:
        a: int = 1
        b: int = 2
        RENAMED: typing.ClassVar[dict] = {"a": "b"}

    with pytest.raises(TypeError, match=r"Clash\.RENAMED: \['a'\] are current field names too"):
        C.from_dict(Clash, {"a": 1})
    assert [f.name for f in dataclasses.fields(Clash)] == ["a", "b"]  # RENAMED is no field
