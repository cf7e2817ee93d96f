"""Tests of the config loader, dotted overrides and the JSON round trip."""

import dataclasses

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
