"""JAX's persistent compilation cache, on by default for the CLI (mpo_jax.compile_cache)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from mpo_jax import compile_cache

FAKE_CLI = str(Path(__file__).with_name("fake_cli.py"))
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def no_cache_dir():
    saved = jax.config.jax_compilation_cache_dir, jax.config.jax_compilation_cache_max_size
    jax.config.update("jax_compilation_cache_dir", None)
    jax.config.update("jax_compilation_cache_max_size", -1)
    yield
    jax.config.update("jax_compilation_cache_dir", saved[0])
    jax.config.update("jax_compilation_cache_max_size", saved[1])


def test_where_the_cache_goes_and_what_turns_it_off(tmp_path, monkeypatch, no_cache_dir):
    monkeypatch.delenv(compile_cache.DISABLE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(compile_cache.DIR_ENV, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_MAX_SIZE", raising=False)
    assert compile_cache.default_dir() == tmp_path / "xdg" / "mpo_jax" / "jax_compilation_cache"
    assert compile_cache.enable(disabled=True) == (None, "--no-compile-cache")
    assert jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv(compile_cache.DISABLE_ENV, "1")
    assert compile_cache.enable()[0] is None and jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv(compile_cache.DISABLE_ENV, "0")  # "0" is not "off"
    path, why = compile_cache.enable()
    assert path == compile_cache.default_dir() and path.is_dir() and why == "on"
    assert jax.config.jax_compilation_cache_dir == str(path)
    assert jax.config.jax_compilation_cache_max_size == compile_cache.MAX_BYTES  # a directory chosen here is capped
    # A directory JAX already has (JAX_COMPILATION_CACHE_DIR, jax.config) is left as it is.
    monkeypatch.setenv(compile_cache.DIR_ENV, str(tmp_path / "ours"))
    assert compile_cache.enable() == (path, "set by JAX's configuration")
    jax.config.update("jax_compilation_cache_dir", None)
    assert compile_cache.enable()[0] == tmp_path / "ours"
    # A directory that cannot be created: the run goes on without the cache.
    jax.config.update("jax_compilation_cache_dir", None)
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(compile_cache.DIR_ENV, str(tmp_path / "file" / "cache"))
    path, why = compile_cache.enable()
    assert path is None and why.startswith("cannot create") and jax.config.jax_compilation_cache_dir is None


def _train(out: Path, cache: Path, *extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != compile_cache.DISABLE_ENV}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), MPO_JAX_COMPILE_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")  # the fake algorithm compiles in well under 1 s
    proc = subprocess.run([sys.executable, FAKE_CLI, "train", "--algo", "fake", "--steps", "96", "--out", str(out),
                           "--no-progress", *extra], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "summary.json").read_text())


def test_a_second_run_of_the_same_shapes_compiles_nothing_new(tmp_path):
    cache = tmp_path / "cache"
    _train(tmp_path / "a", cache)
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "the first run wrote its compiled programs"
    _train(tmp_path / "b", cache)
    assert sorted(p.name for p in cache.iterdir()) == entries, "the second run loaded every program from the cache"
    _train(tmp_path / "c", tmp_path / "off", "--no-compile-cache")
    assert not (tmp_path / "off").exists()


def test_a_second_real_run_loads_its_traced_programs_and_learns_the_same(tmp_path):
    """mpo-jax train twice on builtin:pendulum with one cache: the first run stores its three
    programs (init, train_chunk, evaluate) beside the compilation cache, the second loads them
    (touching them, writing none) and records the same losses and evaluation."""
    env = {k: v for k, v in os.environ.items() if k not in (compile_cache.DISABLE_ENV, "MPO_JAX_NO_PROGRAM_CACHE")}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), MPO_JAX_COMPILE_CACHE_DIR=str(tmp_path / "cache"))
    programs = tmp_path / "cache_programs"

    def train(out):
        proc = subprocess.run([sys.executable, "-m", "mpo_jax", "train", "--algo", "mpo", "--env", "builtin:pendulum",
                               "--preset", "cpu", "--steps", "5248", "--out", str(out), "--no-progress"],
                              capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
        assert proc.returncode == 0, proc.stderr
        assert "program cache" not in proc.stderr, proc.stderr  # no fallback was reported
        records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        loaded = "3 traced programs from the program cache" in proc.stdout + proc.stderr
        return [{k: v for k, v in r.items() if not k.endswith("_s") and "sps" not in k and "time" not in k}
                for r in records], loaded

    first, loaded_first = train(tmp_path / "a")
    stored = {p.name: p.stat().st_mtime_ns for p in programs.glob("*.program")}
    assert sorted(name.split("-")[0] for name in stored) == ["evaluate", "init", "train_chunk"]
    for p in programs.glob("*.program"):
        os.utime(p, ns=(1, 1))
    second, loaded_second = train(tmp_path / "b")
    assert not loaded_first and loaded_second  # the progress lines say where the programs came from
    assert sorted(p.name for p in programs.glob("*.program")) == sorted(stored)  # nothing new
    assert all(p.stat().st_mtime_ns > 1 for p in programs.glob("*.program"))  # all three loaded
    assert any("eval/return_mean" in r for r in first) and first == second



def _compile(n: int) -> None:
    import jax.numpy as jnp

    jax.jit(lambda x: jnp.sin(x) * n + jnp.cos(x) @ jnp.ones((n, n)))(jnp.ones((3, n))).block_until_ready()


def test_entries_written_without_a_size_cap_get_access_times_so_capped_writes_go_on(tmp_path, monkeypatch,
                                                                                      no_cache_dir,
                                                                                      persistent_xla_cache):
    cache = tmp_path / "cache"
    monkeypatch.delenv(compile_cache.DISABLE_ENV, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_MAX_SIZE", raising=False)
    with persistent_xla_cache(cache):  # a writer without a cap: an entry and no access-time file
        _compile(7)
    old = {p.name for p in cache.glob("*-cache")}
    assert old and not list(cache.glob("*-atime"))
    with persistent_xla_cache(cache):  # every program stored; the directory and the cap from enable()
        # mpo_jax turns the cache on with its cap: every old entry gets an access time (its mtime) ...
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv(compile_cache.DIR_ENV, str(cache))
        assert compile_cache.enable() == (cache, "on")
        assert jax.config.jax_compilation_cache_max_size == compile_cache.MAX_BYTES
        for name in old:
            entry = cache / name
            stamp = (cache / name.replace("-cache", "-atime")).read_bytes()
            assert int.from_bytes(stamp, "little") == entry.stat().st_mtime_ns
        assert compile_cache.add_missing_access_times(cache) == 0  # nothing left to add
        # ... so JAX's capped cache, which reads them all before each write, stores the next program.
        _compile(11)
    new = {p.name for p in cache.glob("*-cache")} - old
    assert new and all((cache / n.replace("-cache", "-atime")).exists() for n in new)
