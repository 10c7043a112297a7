"""docs/config_reference.md is what docs/gen_config_reference.py writes from today's config dataclasses."""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import sys
from pathlib import Path

import pytest

from mpo_jax.agents.mpo import MPOConfig
from mpo_jax.agents.npg import NPGConfig
from mpo_jax.agents.trpo import TRPOConfig
from mpo_jax.agents.vmpo import VMPOConfig
from mpo_jax.configs import RunConfig

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs" / "config_reference.md"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_config_reference", ROOT / "docs" / "gen_config_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up while being built
    spec.loader.exec_module(module)
    return module


GEN = _generator()


def test_committed_reference_is_what_the_generator_writes():
    written, expected = REFERENCE.read_text(), GEN.render()
    if written != expected:
        diff = "".join(list(difflib.unified_diff(written.splitlines(True), expected.splitlines(True),
                                                 "committed", "generated", n=0))[:40])
        pytest.fail(f"docs/config_reference.md is stale; run: python docs/gen_config_reference.py\n{diff}")


@pytest.mark.parametrize("cls", [RunConfig, MPOConfig, VMPOConfig, TRPOConfig])
def test_every_config_key_has_a_row_with_its_default(cls):
    text = REFERENCE.read_text()
    missing = [f.name for f in dataclasses.fields(cls) if f"| `{f.name}` | " not in text]
    assert not missing, f"docs/config_reference.md lacks rows for {cls.__name__} keys {missing}"
    mpo = text.split("\n## mpo\n", 1)[1].split("\n## ", 1)[0]
    assert "| `init_alpha_std` | `float` | `10.0` |" in mpo


@dataclasses.dataclass(frozen=True)
class _Base:
    # Group one.
    a: int = 1  # what a is
    # b's meaning, first line,
    # and its second line.
    b: str = "x"

    # Group two.
    c: float = 0.5
    d: bool = True  # d itself

    # Group three.
    # e's meaning under a heading,
    # on two lines.
    e: int = 0

    # f's meaning starts a paragraph and
    # goes on.
    f: int = 0


@dataclasses.dataclass(frozen=True)
class _Child(_Base):
    c: float = 2.0


def test_comment_rules_headings_blocks_trailing_and_inherited():
    docs = {d.name: d for d in GEN.field_docs(_Base)[0]}
    assert docs["a"].meaning == "what a is" and docs["a"].section == "Group one"
    assert docs["b"].meaning == "b's meaning, first line, and its second line."
    assert docs["b"].section == "Group one"
    assert docs["c"].meaning == "" and docs["c"].section == "Group two"
    assert docs["d"].meaning == "d itself" and docs["d"].section == "Group two"
    assert docs["e"].meaning == "e's meaning under a heading, on two lines." and docs["e"].section == "Group three"
    assert docs["f"].meaning == "f's meaning starts a paragraph and goes on." and docs["f"].section == "Group three"
    child = {d.name: d for d in GEN.field_docs(_Child)[0]}
    assert child["c"].default == 2.0 and child["c"].section == "Group two"
    assert [d.name for d in GEN.field_docs(NPGConfig)[0]] == [f.name for f in dataclasses.fields(TRPOConfig)]
    assert {d.name: d.meaning for d in GEN.field_docs(NPGConfig)[0]}["line_search"]
