"""Each algorithm package describes itself (mpo_jax.agents.base.Algorithm); the registry
hands out that description and refuses an inconsistent one."""

import dataclasses

import pytest

from mpo_jax.agents import registry
from mpo_jax.agents.base import Algorithm
from mpo_jax.configs import RunConfig, field_names


@pytest.mark.parametrize("name", registry.KNOWN_ALGORITHMS)
def test_every_package_describes_itself(name):
    algorithm = registry.get_algorithm(name)
    assert isinstance(algorithm, Algorithm) and algorithm.name == name
    config = algorithm.config_cls()
    fields = set(field_names(algorithm.config_cls))
    assert algorithm.vmappable_fields and algorithm.vmappable_fields <= fields
    assert set(algorithm.default_run_overrides) <= set(field_names(RunConfig))
    for preset in algorithm.presets.values():
        assert set(preset.get("algo", {})) <= fields and set(preset.get("run", {})) <= set(field_names(RunConfig))
    if algorithm.validate_for_env is not None:
        algorithm.validate_for_env(config, int(algorithm.default_run_overrides.get("num_envs", 256)))
    if algorithm.check_new_run is not None:
        algorithm.check_new_run(config)
    if algorithm.updates_per_iteration is not None:
        assert algorithm.updates_per_iteration(config) >= 1
    assert (algorithm.prefill_note is not None) == algorithm.off_policy  # only a replay is filled before learning


def test_what_each_algorithm_is():
    get = registry.get_algorithm
    assert [n for n in registry.KNOWN_ALGORITHMS if get(n).off_policy] == ["mpo"]
    assert [n for n in registry.KNOWN_ALGORITHMS if get(n).multi_task] == ["vmpo"]
    assert [n for n in registry.KNOWN_ALGORITHMS if get(n).data_parallel] == ["mpo", "vmpo"]
    mpo = get("mpo")
    config = mpo.config_cls(min_replay_size=1000, sequence_length=4)
    assert "min_replay_size=1000" in mpo.prefill_note(config, 16)
    with pytest.raises(ValueError, match="line_search"):
        get("npg").check_new_run(dataclasses.replace(get("npg").config_cls(), line_search=True))


def test_an_inconsistent_description_is_refused():
    @dataclasses.dataclass(frozen=True)
    class C:
        rate: float = 0.1

    with pytest.raises(ValueError, match="vmappable_fields"):
        Algorithm("c", C, lambda c, e, ee: None, vmappable_fields={"rate", "width"})
    with pytest.raises(TypeError, match="check_new_run"):
        Algorithm("c", C, lambda c, e, ee: None, check_new_run="no")
    with pytest.raises(TypeError, match="config_cls"):
        Algorithm("c", dict, lambda c, e, ee: None)
    algorithm = registry.register_algorithm("c_algo", C, lambda c, e, ee: None, vmappable_fields=("rate",))
    try:
        assert registry.get_algorithm("c_algo").vmappable_fields == frozenset({"rate"})
        assert not algorithm.data_parallel and not algorithm.off_policy
    finally:
        registry.unregister_algorithm("c_algo")
