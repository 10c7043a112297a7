"""The run engine: everything between a command and an algorithm's trainer.

* ``prepare.py``: a new run or a resumed one, every check done before anything
  compiles (:class:`~mpo_jax.runs.prepare.PreparedRun`).
* ``loop.py``: the one host loop between jitted chunks, for one run or for K runs
  vmapped into one program; what a run writes.
* ``evaluate.py``: ``mpo-jax eval`` of a checkpoint.
* a run directory's parts: ``run_dir.py`` (paths, config.json, atomic writes),
  ``run_lock.py``, ``checkpoint.py`` (orbax, checksums), ``metrics.py``
  (metrics.jsonl, TensorBoard), ``tracking.py`` (W&B), ``plots.py``, ``video.py``;
  and of the process: ``progress.py``, ``stop_signals.py``, ``errors.py`` (one-line
  errors and exit codes).

``mpo_jax.cli`` (argument parsing, the commands), ``mpo_jax.sweep`` and the benchmarks
use this package; it uses neither of the first two.
"""
