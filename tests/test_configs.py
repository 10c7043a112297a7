"""Config functions: dict round trips, key=value overrides, and their error messages."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal, Optional

import pytest

from mpo_jax.configs import (
    ConfigError,
    RunConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    parse_value,
    resolve_key,
)


@dataclasses.dataclass(frozen=True)
class Net:
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: Literal["relu", "elu"] = "elu"


@dataclasses.dataclass(frozen=True)
class Cfg:
    learning_rate: float = 3e-4
    batch_size: int = 64
    use_layer_norm: bool = False
    name: str = "default"
    clip: Optional[float] = None
    pair: tuple[int, float] = (1, 0.5)
    net: Net = Net()

    def __post_init__(self):
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate!r} is invalid; allowed: > 0")
        if self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size!r} is invalid; allowed: >= 1")


def test_round_trip_through_json():
    cfg = Cfg(learning_rate=1e-3, clip=2.0, net=Net(hidden_sizes=(32,), activation="relu"))
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert d["net"]["hidden_sizes"] == [32]
    assert config_from_dict(Cfg, d) == cfg


def test_from_dict_missing_keys_take_defaults_and_ints_become_floats():
    cfg = config_from_dict(Cfg, {"learning_rate": 1})
    assert cfg == Cfg(learning_rate=1.0) and isinstance(cfg.learning_rate, float)


def test_from_dict_unknown_key_lists_allowed_and_close_match():
    with pytest.raises(ValueError) as e:
        config_from_dict(Cfg, {"learning_rte": 0.1})
    msg = str(e.value)
    assert "unknown config key 'learning_rte'" in msg
    assert "did you mean 'learning_rate'" in msg
    assert "batch_size" in msg and "use_layer_norm" in msg


def test_from_dict_wrong_type():
    with pytest.raises(ConfigError, match="batch_size: expected an int"):
        config_from_dict(Cfg, {"batch_size": [1]})
    # json.loads reads Infinity and NaN: an edited config.json must not smuggle them in.
    with pytest.raises(ConfigError, match="learning_rate: inf is not a finite number"):
        config_from_dict(Cfg, json.loads('{"learning_rate": Infinity}'))


@pytest.mark.parametrize(
    "override, field, expected",
    [
        ("learning_rate=1e-3", "learning_rate", 1e-3),
        ("batch_size=128", "batch_size", 128),
        ("batch_size=1e3", "batch_size", 1000),
        ("batch_size=1_024", "batch_size", 1024),
        ("use_layer_norm=true", "use_layer_norm", True),
        ("use_layer_norm=True", "use_layer_norm", True),
        ("use_layer_norm=1", "use_layer_norm", True),
        ("use_layer_norm=false", "use_layer_norm", False),
        ("use_layer_norm=0", "use_layer_norm", False),
        ("name=a=b", "name", "a=b"),
        ("clip=0.5", "clip", 0.5),
        ("clip=none", "clip", None),
        ("pair=3,2.5", "pair", (3, 2.5)),
    ],
)
def test_apply_overrides_parses_by_annotation(override, field, expected):
    cfg = apply_overrides(Cfg(clip=1.0), [override])
    assert getattr(cfg, field) == expected
    assert type(getattr(cfg, field)) is type(expected)


def test_tuple_and_nested_overrides():
    cfg = apply_overrides(Cfg(), ["net.hidden_sizes=512,256,128", "net.activation=relu"])
    assert cfg.net == Net(hidden_sizes=(512, 256, 128), activation="relu")
    assert apply_overrides(Cfg(), ["net.hidden_sizes=(64,)"]).net.hidden_sizes == (64,)
    assert apply_overrides(Cfg(), {"batch_size": "8"}).batch_size == 8


def test_last_override_wins_and_original_untouched():
    base = Cfg()
    cfg = apply_overrides(base, ["batch_size=8", "batch_size=16"])
    assert cfg.batch_size == 16 and base.batch_size == 64


@pytest.mark.parametrize(
    "override, message",
    [
        ("learning_rate=abc", "learning_rate: could not parse 'abc' as float"),
        ("learning_rate=inf", "learning_rate: 'inf' is not a finite number"),
        ("learning_rate=-Infinity", "learning_rate: '-Infinity' is not a finite number"),
        ("learning_rate=nan", "learning_rate: 'nan' is not a finite number"),
        ("clip=inf", "clip: 'inf' is not a finite number"),
        ("batch_size=1.5", "batch_size: could not parse '1.5' as int"),
        ("use_layer_norm=maybe", "use_layer_norm: could not parse 'maybe' as bool"),
        ("net.hidden_sizes=256,x", "net.hidden_sizes: could not parse '256,x' as tuple[int, ...]"),
        ("pair=1,2,3", "pair: expected 2 comma-separated values"),
        ("net.activation=gelu", "net.activation: 'gelu' is not one of the allowed values: relu, elu"),
        ("net=3", "net: is a group of settings"),
        ("batch_size.x=3", "batch_size: is a single value"),
        ("novalue", "is not of the form key=value"),
    ],
)
def test_bad_values_name_the_field(override, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Cfg(), [override])
    assert message in str(e.value)


def test_unknown_override_key_suggests():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Cfg(), ["batchsize=3"])
    assert "did you mean 'batch_size'" in str(e.value)
    with pytest.raises(ConfigError) as e:
        apply_overrides(Cfg(), ["net.hiden_sizes=3"])
    assert "did you mean 'net.hidden_sizes'" in str(e.value)


def test_post_init_errors_surface_unchanged():
    with pytest.raises(ValueError) as direct:
        Cfg(learning_rate=-1.0)
    with pytest.raises(ValueError) as via_override:
        apply_overrides(Cfg(), ["learning_rate=-1"])
    assert type(via_override.value) is ValueError  # not wrapped in ConfigError
    assert str(via_override.value) == str(direct.value)
    with pytest.raises(ValueError) as via_dict:
        config_from_dict(Cfg, {"batch_size": 0})
    assert str(via_dict.value) == "batch_size=0 is invalid; allowed: >= 1"


def test_overrides_are_validated_together():
    @dataclasses.dataclass(frozen=True)
    class Range:
        low: int = 0
        high: int = 1

        def __post_init__(self):
            if self.low > self.high:
                raise ValueError(f"low={self.low} is invalid; allowed: <= high ({self.high})")

    # Raising low above the old high is fine when high is raised in the same call.
    assert apply_overrides(Range(), ["low=5", "high=10"]) == Range(5, 10)


def test_parse_value_direct():
    assert parse_value("7", int, "k") == 7
    assert parse_value("1,2", tuple[float, ...], "k") == (1.0, 2.0)
    assert parse_value("", tuple[int, ...], "k") == ()


def test_run_config_defaults_valid_and_round_trip():
    run = RunConfig()
    assert run.algo == "mpo" and run.env == "dmc:CartpoleBalance"
    assert config_from_dict(RunConfig, json.loads(json.dumps(config_to_dict(run)))) == run


@pytest.mark.parametrize(
    "override, message",
    [
        ("num_envs=0", "num_envs=0 is invalid; allowed: >= 1"),
        ("total_env_steps=-5", "total_env_steps=-5 is invalid; allowed: >= 1"),
        ("impl=cuda", "impl='cuda' is invalid; allowed: jax, warp"),
        ("keep_checkpoints=0", "keep_checkpoints=0 is invalid; allowed: >= 1"),
        ("episode_length=-1", "episode_length=-1 is invalid"),
    ],
)
def test_run_config_validation(override, message):
    with pytest.raises(ValueError) as e:
        apply_overrides(RunConfig(), [override])
    assert message in str(e.value)


def test_registered_algorithm_configs_round_trip():
    from mpo_jax.agents import registry

    for name in registry.available_algorithms():
        algo = registry.get_algorithm(name)
        cfg = algo.config_cls()
        assert config_from_dict(algo.config_cls, json.loads(json.dumps(config_to_dict(cfg)))) == cfg


@pytest.mark.parametrize("key, expected", [
    ("num_envs", ("run", "num_envs")),            # a RunConfig field
    ("epsilon", ("algo", "epsilon")),             # an algorithm field
    ("run.seed", ("run", "seed")),                # explicit prefixes win ...
    ("algo.seed", ("algo", "seed")),              # ... also for a field both configs have
    ("algo.sub.x", ("algo", "sub.x")),            # nested fields keep their dots
])
def test_resolve_key_sorts_keys_into_run_and_algo(key, expected):
    assert resolve_key(key, ["num_envs", "seed"], ["epsilon", "seed", "sub"]) == expected


@pytest.mark.parametrize("key, match", [
    ("seed", "ambiguous.*run.seed"),
    ("epsilom", "unknown config key 'epsilom'.*did you mean 'epsilon'"),
    ("run.epsilon", "unknown run config key 'epsilon'"),
    ("algo.num_envs", "unknown fake config key 'num_envs'"),
])
def test_resolve_key_refuses_unknown_and_ambiguous_keys(key, match):
    with pytest.raises(ConfigError, match=match):
        resolve_key(key, ["num_envs", "seed"], ["epsilon", "seed"], "fake")


def test_resolve_key_without_algorithm_fields_sends_bare_non_run_keys_to_the_algorithm():
    # Sweep files resolve keys before the algorithm's config is at hand: a bare key
    # that is not a run field is the algorithm's (its config validation names typos).
    assert resolve_key("epsilom", ["num_envs"], None) == ("algo", "epsilom")
    assert resolve_key("num_envs", ["num_envs"], None) == ("run", "num_envs")
    assert resolve_key("algo.num_envs", ["num_envs"], None) == ("algo", "num_envs")
    with pytest.raises(ConfigError, match="unknown run config key"):
        resolve_key("run.nope", ["num_envs"], None)


def test_a_saved_config_without_a_new_field_takes_its_legacy_value():
    from mpo_jax.agents.vmpo import VMPOConfig
    from mpo_jax.configs import config_from_saved_dict, saved_defaults

    assert VMPOConfig().dual_parametrization == "log"
    assert config_from_dict(VMPOConfig, {}).dual_parametrization == "log"  # a new config
    assert config_from_saved_dict(VMPOConfig, {}).dual_parametrization == "softplus"  # a run saved before
    assert config_from_saved_dict(VMPOConfig, {"dual_parametrization": "log"}).dual_parametrization == "log"
    defaults = saved_defaults(VMPOConfig)
    assert defaults == {**config_to_dict(VMPOConfig()), "dual_parametrization": "softplus"}
    assert saved_defaults(RunConfig) == config_to_dict(RunConfig())  # no legacy values declared
    with pytest.raises(ValueError, match="dual_parametrization=.* allowed: softplus, log"):
        VMPOConfig(dual_parametrization="exp")
