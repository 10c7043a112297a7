"""The README opens with the two commands CI relies on and points to the generated config reference."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CI = (ROOT / ".ci" / "run").read_text()


def test_readme_points_to_the_generated_config_reference():
    # Every key's row lives in docs/config_reference.md (tests/test_config_reference.py keeps it current).
    assert "docs/config_reference.md" in README
    assert (ROOT / "docs" / "config_reference.md").is_file()


def test_readme_opens_with_the_two_commands_and_ci_runs_the_second():
    block = README.split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    assert block == ["pip install -e . && mpo-jax train", "pip install -e '.[test]' && pytest"]
    assert "pip install -e '.[test]' && pytest" in CI
