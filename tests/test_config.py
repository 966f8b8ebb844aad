import dataclasses

import pytest

from drive_r1.config import ConfigError, describe, load_config, opt, to_toml


@dataclasses.dataclass
class Inner:
    lr: float = opt(1e-3, "learning rate")
    steps: int = opt(10, "optimizer steps")
    mode: str = opt("grpo", "loss aggregation")


@dataclasses.dataclass
class Outer:
    name: str = opt("run", "run name")
    inner: Inner = opt(Inner(), "training")
    tags: list[str] = opt([], "free tags")
    init: str | None = opt(None, "checkpoint to start from")


def test_defaults_file_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('name = "x"\n[inner]\nlr = 2\n')
    cfg = load_config(Outer, p, ["inner.steps=5", "init=runs/a/b", "tags=['a', 'b']"])
    assert cfg.name == "x" and cfg.inner.lr == 2.0 and isinstance(cfg.inner.lr, float)
    assert cfg.inner.steps == 5 and cfg.inner.mode == "grpo"
    assert cfg.init == "runs/a/b" and cfg.tags == ["a", "b"]
    # instances do not share mutable defaults
    assert Outer().inner is not Outer().inner


def test_unknown_key_names_dotted_key(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[inner]\nlrr = 2\n")
    with pytest.raises(ConfigError, match=r"c.toml: unknown key 'inner.lrr'"):
        load_config(Outer, p)


def test_wrong_type_names_key():
    with pytest.raises(ConfigError, match=r"key 'inner.steps': expected an integer"):
        load_config(Outer, None, ["inner.steps=1.5"])
    with pytest.raises(ConfigError, match=r"key 'inner': expected a table"):
        load_config(Outer, None, ["inner=3"])


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(Outer, p)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(Outer, tmp_path / "nope.toml")


def test_round_trip_through_toml(tmp_path):
    cfg = load_config(Outer, None, ["inner.lr=0.5", "tags=['q']", "init=a/b"])
    p = tmp_path / "resolved.toml"
    p.write_text(to_toml(cfg))
    assert load_config(Outer, p) == cfg
    assert load_config(Outer, None) != cfg
    assert any("inner.lr = 0.001  # learning rate" in line for line in describe(Outer))


@dataclasses.dataclass
class Commented:
    # a comment block above the field
    # that runs over two lines
    above: int = 1
    both: int = 2  # the trailing comment wins
    # not a field's: a blank line follows

    none: int = 3


def test_describe_reads_the_comment_above_a_field_when_it_has_no_trailing_one():
    lines = describe(Commented)
    assert "  above = 1  # a comment block above the field that runs over two lines" in lines
    assert "  both = 2  # the trailing comment wins" in lines
    assert "  none = 3  # " in lines


def test_every_key_of_every_recipe_and_the_pipeline_is_documented():
    from drive_r1.pipeline import PipelineConfig
    from drive_r1.recipes.grpo import GRPORecipe
    from drive_r1.recipes.sft import SFTRecipe

    for cls in (GRPORecipe, SFTRecipe, PipelineConfig):
        bare = [line for line in describe(cls) if line.rstrip().endswith("#")]
        assert not bare, f"{cls.__name__}: keys without a comment: {bare}"
