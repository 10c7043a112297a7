"""Sweep files: expansion order and counts, deterministic random draws, clear errors."""

import hashlib
import itertools
import re

import numpy as np
import pytest

from mpo_jax.runs.errors import UsageError
from mpo_jax.sweep import expand, load_sweep, parse_sweep
from mpo_jax.sweep.spec import draw_random

DOC = {
    "algo": "mpo",
    "tasks": ["builtin:pendulum", "builtin:point_mass"],
    "steps": 1000,
    "seeds": 3,
    "sweep_seed": 5,
    "run": {"num_envs": 8},
    "config": {"policy_hidden_sizes": [16, 16]},
    "grid": {"critic_learning_rate": [1e-4, 3e-4], "algo.discount": [0.9, 0.99]},
    "random": {"samples": 2, "params": {"epsilon": {"log_uniform": [0.01, 1.0]},
                                        "retrace_lambda": {"uniform": [0.5, 0.9]},
                                        "num_samples": {"int_uniform": [4, 6]},
                                        "activation": {"choice": ["elu", "relu"]}}},
}


def test_expansion_is_tasks_x_grid_x_random_x_seeds_in_order():
    sweep = parse_sweep(DOC)
    runs = expand(sweep)
    assert len(runs) == 2 * (2 * 2) * 2 * 3
    draws = draw_random(sweep)
    expected = []
    for task in DOC["tasks"]:
        for lr, disc in itertools.product([1e-4, 3e-4], [0.9, 0.99]):
            for draw in draws:
                for seed in (0, 1, 2):
                    expected.append((task, {"critic_learning_rate": lr, "algo.discount": disc, **draw}, seed))
    assert [(r.task, dict(r.hparams), r.seed) for r in runs] == expected
    assert len({r.name for r in runs}) == len(runs)
    # Runs of one variant differ only in seed; base overrides come first, then the axes.
    first = runs[0]
    assert first.overrides[:2] == ("run.num_envs=8", "algo.policy_hidden_sizes=16,16")
    assert "critic_learning_rate=0.0001" in first.overrides and "algo.discount=0.9" in first.overrides
    assert {r.variant for r in runs[:3]} == {first.variant} and runs[3].variant != first.variant


def test_random_draws_are_deterministic_in_range_and_per_key():
    sweep = parse_sweep(DOC)
    a, b = draw_random(sweep), draw_random(parse_sweep(DOC))
    assert a == b
    other = draw_random(parse_sweep({**DOC, "sweep_seed": 6}))
    assert [d["epsilon"] for d in other] != [d["epsilon"] for d in a]
    many = draw_random(parse_sweep({**DOC, "random": {**DOC["random"], "samples": 400}}))
    eps = np.array([d["epsilon"] for d in many])
    assert eps.min() >= 0.01 and eps.max() <= 1.0
    # log-uniform: log10(eps) is uniform on [-2, 0], so about half the draws lie below 0.1.
    assert 0.4 < np.mean(eps < 0.1) < 0.6
    lam = np.array([d["retrace_lambda"] for d in many])
    assert lam.min() >= 0.5 and lam.max() <= 0.9 and abs(lam.mean() - 0.7) < 0.03
    assert {d["num_samples"] for d in many} == {4, 5, 6}
    assert {d["activation"] for d in many} == {"elu", "relu"}
    # The first draws of a longer sweep are the draws of the shorter one, and adding
    # a key leaves the other keys' draws alone.
    assert many[:2] == a
    params = {**DOC["random"]["params"], "discount": {"uniform": [0.9, 0.99]}}
    grid = {"critic_learning_rate": [1e-4]}
    extra = draw_random(parse_sweep({**DOC, "grid": grid, "random": {"samples": 2, "params": params}}))
    assert [d["epsilon"] for d in extra] == [d["epsilon"] for d in a]


def test_seed_list_single_env_and_no_axes():
    sweep = parse_sweep({"env": "builtin:pendulum", "seeds": [3, 9]})
    runs = expand(sweep)
    assert [(r.task, r.seed) for r in runs] == [("builtin:pendulum", 3), ("builtin:pendulum", 9)]
    assert runs[0].variant == runs[1].variant and runs[0].hparams == {}
    assert parse_sweep({"env": "x", "seeds": 2, "seed_start": 10}).seeds == (10, 11)


def test_toml_and_yaml_files_give_the_same_sweep(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text('algo = "mpo"\ntasks = ["builtin:pendulum"]\nseeds = 2\n[grid]\ndiscount = [0.9, 0.99]\n'
                    '[random]\nsamples = 2\n[random.params]\nepsilon = { log_uniform = [0.01, 1.0] }\n')
    yaml = tmp_path / "s.yaml"
    yaml.write_text("algo: mpo\ntasks: [builtin:pendulum]\nseeds: 2\ngrid:\n  discount: [0.9, 0.99]\n"
                    "random:\n  samples: 2\n  params:\n    epsilon: {log_uniform: [0.01, 1.0]}\n")
    a, b = load_sweep(toml), load_sweep(yaml)
    assert a.name == b.name == "s"
    assert [r.overrides for r in expand(a)] == [r.overrides for r in expand(b)]


@pytest.mark.parametrize("doc, match", [
    ({"env": "x", "sede": 1}, "unknown sweep key 'sede'.*seeds"),
    ({"env": "x", "tasks": ["y"]}, "either 'tasks'"),
    ({"env": "x", "seeds": 0}, "seeds.*>= 1"),
    ({"env": "x", "grid": {"lr": []}}, "grid.lr.*non-empty list"),
    ({"env": "x", "random": {"samples": 2, "params": {"lr": {"normal": [0, 1]}}}}, "unknown distribution 'normal'"),
    ({"env": "x", "random": {"params": {"lr": {"log_uniform": [0, 1]}}}}, "low > 0"),
    ({"env": "x", "random": {"params": {"lr": {"uniform": [2, 1]}}}}, "low <= high"),
    ({"env": "x", "grid": {"discount": [1]}, "random": {"params": {"discount": {"uniform": [0, 1]}}}},
     "also a grid axis"),
    ({"env": "x", "grid": {"lr": [1]}}, r"grid.lr: unknown config key 'lr'"),
    ({"env": "x", "config": {"epsilon_mu": 0.1}}, r"config.epsilon_mu: unknown mpo config key.*did you mean.*'epsilon_mean'"),
    ({"env": "x", "grid": {"algo": {"discount": [0.9, 0.99]}}}, r'dotted key must be quoted in TOML: "algo.discount"'),
    ({"env": "x", "algo": "ppo"}, r"sweep.algo: .*ppo"),
    ({"env": "x", "grid": {"run.nope": [1, 2]}}, r"grid.run.nope: unknown run config key 'nope'"),
    ({"env": "x", "random": {"params": {"run.nope": {"uniform": [0, 1]}}}},
     r"random.params.run.nope: unknown run config key 'nope'"),
])
def test_bad_sweeps_are_rejected_with_the_key_named(doc, match):
    with pytest.raises(UsageError, match=match):
        parse_sweep(doc)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        load_sweep(tmp_path / "nope.toml")
    (tmp_path / "s.json").write_text("{}")
    with pytest.raises(UsageError, match="allowed: .toml, .yaml"):
        load_sweep(tmp_path / "s.json")
    (tmp_path / "bad.toml").write_text("grid = [")
    with pytest.raises(UsageError, match="not valid TOML"):
        load_sweep(tmp_path / "bad.toml")
    with pytest.raises(UsageError, match="names no task"):
        expand(parse_sweep({}))


@pytest.mark.parametrize("axes, match", [
    ({"grid": {"critic_learning_rate": [1e-4], "algo.critic_learning_rate": [3e-4]}},
     r"grid.algo.critic_learning_rate: names the same field as grid key 'critic_learning_rate'"),
    ({"grid": {"run.num_envs": [4], "num_envs": [8]}}, r"grid.num_envs: names the same field as grid key 'run.num_envs'"),
    ({"grid": {"discount": [0.9]}, "random": {"params": {"algo.discount": {"uniform": [0.9, 0.99]}}}},
     r"random.params.algo.discount: names the same field as grid key 'discount'"),
    ({"random": {"params": {"epsilon": {"uniform": [0.1, 0.2]}, "algo.epsilon": {"uniform": [0.1, 0.2]}}}},
     r"random.params.algo.epsilon: names the same field as random key 'epsilon'"),
])
def test_one_field_under_two_spellings_is_one_axis_and_is_refused(axes, match):
    with pytest.raises(UsageError, match=match):
        parse_sweep({"env": "x", **axes})


@pytest.mark.parametrize("doc, key, hint", [
    ({"grid": {"seed": [1, 2]}}, "seed", "seeds = N"),
    ({"grid": {"run.seed": [1, 2]}}, "seed", "seeds = N"),
    ({"random": {"params": {"algo.seed": {"int_uniform": [0, 9]}}}}, "seed", "seeds = N"),
    ({"grid": {"run.env": ["builtin:pendulum"]}}, "env", "tasks = "),
    ({"run": {"total_env_steps": 100}}, "total_env_steps", "steps = N"),
    ({"config": {"algo": "vmpo"}}, "algo", "top-level `algo"),
    ({"grid": {"algo": ["mpo", "vmpo"]}}, "algo", "top-level `algo"),
])
def test_fields_the_sweep_sets_are_refused_with_the_sweep_key_to_use(doc, key, hint):
    with pytest.raises(UsageError, match=rf"'{key}' is set by the sweep for every run.*{hint}"):
        parse_sweep({"env": "x", **doc})


def test_duplicate_grid_values_are_refused():
    with pytest.raises(UsageError, match=r"grid.discount: 0.9 is listed twice"):
        parse_sweep({"env": "x", "grid": {"discount": [0.9, 0.99, 0.9]}})
    with pytest.raises(UsageError, match=r"grid.num_samples: 4 and 4.0 are the same value"):
        parse_sweep({"env": "x", "grid": {"num_samples": [4, 4.0]}})
    with pytest.raises(UsageError, match=r"grid.policy_hidden_sizes: \[8, 8\] is listed twice"):
        parse_sweep({"env": "x", "grid": {"policy_hidden_sizes": [[8, 8], [8], [8, 8]]}})
    assert len(expand(parse_sweep({"env": "x", "grid": {"policy_hidden_sizes": [[8, 8], [8]]}}))) == 2


def _names(**doc):
    return [r.name for r in expand(parse_sweep({"algo": "mpo", "env": "builtin:pendulum", **doc}))]


def test_only_labels_that_print_alike_are_told_apart_and_names_stay_stable():
    assert _names(grid={"discount": [0.99, 0.9]}) == ["builtin_pendulum__discount=0.99__s0",
                                                      "builtin_pendulum__discount=0.9__s0"]
    # 0.9900001 prints like 0.99: the one appended gets a hash of its exact value, the
    # others keep their names (they used to be renamed 000-..., 001-..., 002-...).
    grown = _names(grid={"discount": [0.99, 0.9, 0.9900001]})
    assert grown[:2] == ["builtin_pendulum__discount=0.99__s0", "builtin_pendulum__discount=0.9__s0"]
    suffix = hashlib.sha256(b"discount=0.9900001").hexdigest()[:8]
    assert grown[2] == f"builtin_pendulum__discount=0.99-{suffix}__s0"
    # More random samples keep the names of the earlier draws, collisions or not.
    params = {"epsilon": {"uniform": [0.1, 0.2]}}
    few, many = _names(random={"samples": 3, "params": params}), _names(random={"samples": 300, "params": params})
    assert many[:3] == few and len(set(many)) == 300
    assert all(re.fullmatch(r"builtin_pendulum__epsilon=0\.1\d{3}__s0", n) for n in few)
    assert sum(bool(re.fullmatch(r".*epsilon=0\.1\d{3}-[0-9a-f]{8}__s0", n)) for n in many) > 10  # 300 draws, 4 digits
    # Equal draws of a choice are told apart by their draw index.
    choice = {"activation": {"choice": ["elu", "relu"]}}
    four, eight = _names(random={"samples": 4, "params": choice}), _names(random={"samples": 8, "params": choice})
    assert eight[:4] == four and len(set(eight)) == 8
    assert {n for n in four if "-" not in n} == {"builtin_pendulum__activation=elu__s0",
                                                 "builtin_pendulum__activation=relu__s0"}


def test_yaml_exponent_literals_are_floats_as_in_toml(tmp_path):
    # PyYAML alone (YAML 1.1) reads 1e-4 as the string "1e-4".
    toml = tmp_path / "s.toml"
    toml.write_text('algo = "mpo"\ntasks = ["builtin:pendulum"]\nsteps = 1000\n'
                    '[grid]\ncritic_learning_rate = [1e-4, 3E-4]\n'
                    '[random]\nsamples = 3\n[random.params]\n'
                    'policy_learning_rate = { log_uniform = [1e-5, 1e-3] }\n'
                    'epsilon = { uniform = [5e-2, 2e-1] }\n'
                    'activation = { choice = ["1e-3", "elu"] }\n')
    yaml = tmp_path / "s.yaml"
    yaml.write_text("algo: mpo\ntasks: [builtin:pendulum]\nsteps: 1e3\n"
                    "grid:\n  critic_learning_rate: [1e-4, 3E-4]\n"
                    "random:\n  samples: 3\n  params:\n"
                    "    policy_learning_rate: {log_uniform: [1e-5, 1e-3]}\n"
                    "    epsilon: {uniform: [.5e-1, +2e-1]}\n"
                    "    activation: {choice: ['1e-3', elu]}\n")
    a, b = load_sweep(toml), load_sweep(yaml)
    assert b.grid["critic_learning_rate"] == [1e-4, 3e-4] and b.steps == 1000
    assert b.random_params["epsilon"] == {"uniform": [0.05, 0.2]}
    assert b.random_params["activation"] == {"choice": ["1e-3", "elu"]}  # quoted: still a string
    ra, rb = expand(a), expand(b)
    assert len(ra) == 6
    assert [(r.name, dict(r.hparams), r.overrides) for r in ra] == [(r.name, dict(r.hparams), r.overrides) for r in rb]
    assert "critic_learning_rate=0.0001" in rb[0].overrides


def test_variants_bundle_settings_and_multiply_the_grid_in_file_order(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text('algo = "mpo"\ntasks = ["builtin:pendulum", "builtin:point_mass"]\nseeds = 2\n'
                    '[config]\ntanh_mean = true\nnum_samples = 8\n'
                    '[variants.tanh_mean]\n'
                    '[variants.squashed]\naction_squash = "tanh"\ntanh_mean = false\n'
                    '[variants.penalty]\ntanh_mean = false\naction_penalization = true\n'
                    '[grid]\ndiscount = [0.9, 0.99]\n')
    runs = expand(load_sweep(path))
    assert len(runs) == 2 * 3 * 2 * 2
    settings = {"tanh_mean": {}, "squashed": {"action_squash": "tanh", "tanh_mean": False},
                "penalty": {"tanh_mean": False, "action_penalization": True}}
    expected = [(task, name, {**s, "discount": d}, seed) for task in ("builtin:pendulum", "builtin:point_mass")
                for name, s in settings.items() for d in (0.9, 0.99) for seed in (0, 1)]
    assert [(r.task, r.variant.split("__")[1].split("_discount")[0], dict(r.hparams), r.seed) for r in runs] == expected
    assert runs[0].name == "builtin_pendulum__tanh_mean_discount=0.9__s0"
    assert runs[4].name == "builtin_pendulum__squashed_discount=0.9__s0"
    # The base tables come first, then the variant's settings (which override them), then the axes.
    assert runs[4].overrides == ("algo.tanh_mean=true", "algo.num_samples=8", "action_squash=tanh", "tanh_mean=false",
                                 "discount=0.9")
    assert len({r.name for r in runs}) == len(runs) and len({r.variant for r in runs}) == len(runs) // 2
    # Each run's config is what --set gives: the variant's value wins over [config].
    from mpo_jax.sweep.runner import prepare_spec

    prepared = prepare_spec(runs[4], tmp_path / runs[4].name)
    assert prepared.algo_config.action_squash == "tanh" and prepared.algo_config.tanh_mean is False
    assert prepare_spec(runs[0], tmp_path / runs[0].name).algo_config.tanh_mean is True


def test_variants_without_axes_are_named_by_their_names():
    runs = expand(parse_sweep({"env": "builtin:pendulum", "variants": {"a": {"discount": 0.9}, "b": {}}}))
    assert [(r.name, dict(r.hparams)) for r in runs] == [("builtin_pendulum__a__s0", {"discount": 0.9}),
                                                          ("builtin_pendulum__b__s0", {})]


@pytest.mark.parametrize("variants, extra, match", [
    ({"a b": {}}, {}, r"variants.a b: a variant name is letters, digits"),
    ({"x": 5}, {}, r"variants.x: expected a table of key = value"),
    ({"x": {"discount": 0.9}}, {"grid": {"algo.discount": [0.9, 0.99]}},
     r"variants.x.discount: names the same field as grid key 'algo.discount'"),
    ({"x": {"epsilon": 0.1}}, {"random": {"params": {"algo.epsilon": {"uniform": [0.1, 0.2]}}}},
     r"random.params.algo.epsilon: names a field that variant 'x' sets"),
    ({"x": {"discount": 0.9, "algo.discount": 0.8}}, {}, r"variants.x.algo.discount: names the same field as 'discount'"),
    ({"x": {"run.seed": 1}}, {}, r"variants.x.run.seed: 'seed' is set by the sweep for every run"),
    ({"x": {"epsilon_mu": 0.1}}, {}, r"variants.x.epsilon_mu: unknown config key 'epsilon_mu'"),
    ({"x": {"algo": {"discount": 0.9}}}, {}, r'variants.x.algo: .*dotted key must be quoted in TOML: "algo.discount"'),
    ({"x": {"discount": None}}, {}, r"variants.x.discount: sweep value None"),
])
def test_bad_variants_are_rejected_with_the_variant_and_key_named(variants, extra, match):
    with pytest.raises(UsageError, match=match):
        parse_sweep({"env": "x", "variants": variants, **extra})
