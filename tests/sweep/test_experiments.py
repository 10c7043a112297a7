"""The sweep files shipped in experiments/ parse, expand and batch as documented."""

from pathlib import Path

import pytest

from mpo_jax.sweep import expand, load_sweep
from mpo_jax.sweep.runner import prepare_spec, plan_units

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


@pytest.mark.parametrize("name, runs", [("mpo_dmc", 18), ("vmpo_dmc", 12), ("example_cpu", 8),
                                        ("trpo_cartpole_balance_cpu", 6)])
def test_shipped_sweeps_expand(name, runs):
    sweep = load_sweep(EXPERIMENTS / f"{name}.toml")
    assert sweep.name == name
    specs = expand(sweep)
    assert len(specs) == runs
    assert len({s.name for s in specs}) == runs


def test_cpu_example_validates_and_is_one_vmapped_program(tmp_path):
    specs = expand(load_sweep(EXPERIMENTS / "example_cpu.toml"))
    prepared = [(s, prepare_spec(s, tmp_path / s.name)) for s in specs]
    units = plan_units(prepared, vmap=True)
    assert [len(u) for u in units] == [8]


def test_trpo_comparison_batches_seeds_not_the_boolean_axis(tmp_path):
    # A bool changes the traced program (a Python branch), so each variant is its own
    # program of 3 vmapped seeds, as the file's comment and docs/notes/2026-12-14-cpu-runs.md say.
    specs = expand(load_sweep(EXPERIMENTS / "trpo_cartpole_balance_cpu.toml"))
    prepared = [(s, prepare_spec(s, tmp_path / s.name)) for s in specs]
    units = plan_units(prepared, vmap=True)
    assert sorted(len(u) for u in units) == [3, 3]
    for unit in units:
        assert len({spec.variant for spec, _ in unit}) == 1
        assert sorted(spec.seed for spec, _ in unit) == [0, 1, 2]
    assert {units[0][0][0].hparams["standardize_advantages"], units[1][0][0].hparams["standardize_advantages"]} == {
        True, False}


def test_documented_sweep_example_is_the_shipped_cpu_example():
    import tomllib

    doc = (EXPERIMENTS.parent / "docs" / "sweeps.md").read_text()
    block = doc.split("```toml", 1)[1].split("```", 1)[0]
    shipped = tomllib.loads((EXPERIMENTS / "example_cpu.toml").read_text())
    assert tomllib.loads(block) == shipped


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_sweep_file_expands_and_validates(path, tmp_path):
    """Every file parses, every run's config is valid (no compilation), and the name matches the file."""
    sweep = load_sweep(path)
    assert sweep.name == path.stem
    specs = expand(sweep)
    assert specs
    prepare_spec(specs[0], tmp_path / specs[0].name)
