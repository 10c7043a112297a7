"""``mpo-jax`` in a fresh process with the tests' ``fake`` algorithm (conftest.py) registered.

``python tests/cli/fake_cli.py train --algo fake ...`` runs ``main([...])`` and exits with its
code, so that tests can run two real processes, send signals, or set resource limits.
``FAKE_CHUNK_SLEEP=S`` makes every ``train_chunk`` call take at least S more seconds of wall
time (on the host, after the jitted chunk), so that a test can act while a run trains.
``FAKE_CHUNK_BUSY=S`` instead spends about S seconds in one C call that neither checks for
signals nor lets Python handlers run (``hashlib.pbkdf2_hmac``), as a long XLA computation does;
with ``FAKE_BUSY_MARK=PATH`` each chunk first writes its number to PATH, so that a test can
signal the process while it is inside that call.
``FAKE_FSIZE_LIMIT=B`` sets ``RLIMIT_FSIZE`` to B bytes first (in this process: a test's
``preexec_fn`` would fork the multithreaded pytest process), so that writes past B bytes
fail with ``EFBIG``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import time
from pathlib import Path


def _load_conftest():
    spec = importlib.util.spec_from_file_location("fake_cli_conftest", Path(__file__).with_name("conftest.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file runs
    spec.loader.exec_module(module)
    return module


def main() -> int:
    limit = os.environ.get("FAKE_FSIZE_LIMIT")
    if limit:
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (int(limit), int(limit)))
    from mpo_jax.agents import registry
    from mpo_jax.cli.main import main as cli_main

    conftest = _load_conftest()
    sleep = float(os.environ.get("FAKE_CHUNK_SLEEP", "0"))
    busy = float(os.environ.get("FAKE_CHUNK_BUSY", "0"))
    iterations = 0
    mark = os.environ.get("FAKE_BUSY_MARK")
    if busy > 0:  # calibrate: pbkdf2 iterations per second, the fastest of 5 tries (a loaded
        # machine slows some of them; the fastest gives the longest call, never a shorter one)
        fastest = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            hashlib.pbkdf2_hmac("sha256", b"x", b"salt", 20_000)
            fastest = min(fastest, time.perf_counter() - t0)
        iterations = max(1, int(busy * 20_000 / max(fastest, 1e-6)))
    chunks = [0]

    def make_trainer(config, env, eval_env):
        trainer = conftest.make_fake_trainer(config, env, eval_env)
        if sleep <= 0 and busy <= 0:
            return trainer
        jitted = trainer.train_chunk

        def train_chunk(state):
            out = jitted(state)
            if sleep > 0:
                time.sleep(sleep)
            chunks[0] += 1
            if mark:
                Path(mark).write_text(str(chunks[0]))
            if iterations:
                hashlib.pbkdf2_hmac("sha256", b"x", b"salt", iterations)
            return out

        train_chunk.lower = jitted.lower  # the run loop compiles ahead of time through .lower
        return trainer._replace(train_chunk=train_chunk)

    registry.register_algorithm("fake", conftest.FakeConfig, make_trainer,
                                default_run_overrides={"env": "builtin:point_mass", "num_envs": 4,
                                                       "eval_num_envs": 3, "episode_length": 10})
    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
