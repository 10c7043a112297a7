"""Data parallelism of a trainer over several devices with ``jax.shard_map``.

Legend: ``N`` devices on the 1-D mesh axis ``"data"``, ``E`` envs in total,
``E_l = E / N`` envs per device.

A trainer built with ``devices=N > 1`` runs its ``train_chunk`` as one
``shard_map`` program: every device steps its ``E_l`` envs (the env batch and,
for MPO, the replay columns ``[C, E, ...]`` are split along the env axis) while
parameters, optimiser and dual states, RNG keys and counters are replicated. The
program is written so that it computes *the same numbers as the single-device
run on the same global batch*, up to float reduction order:

* RNG. Every random draw that the single-device program makes for the whole
  batch (action noise, fresh env resets, MPO's target-policy samples) is made
  here for the whole batch too, from the same replicated key, and each device
  keeps its rows (:meth:`DataParallel.sample_global`). Env ``e`` of device ``d``
  therefore sees exactly the randomness of env ``d * E_l + e`` of the
  single-device run. The cost is generating ``N`` times more random numbers than
  strictly needed, negligible next to the networks and the simulator.
* Batches. Indices that pick training samples (replay sequences, V-MPO's
  minibatch permutation) are drawn globally; a device takes its contiguous
  share ``[d * B / N, (d + 1) * B / N)`` of the global batch, so the
  concatenation over devices is the single-device batch in the same order.
* Reductions. Losses are the global-batch losses (``pmean`` / ``psum`` /
  ``all_gather`` inside, ``axis_name`` in :mod:`mpo_jax.losses.vmpo`, so V-MPO's
  top-k is over the global batch), and the trainers average the per-device
  gradients with ``pmean``. The ``shard_map`` runs with ``check_vma=False``
  (MJX's solver mixes replicated model constants and per-env data in
  ``lax.cond`` branches, which the replication type check rejects), where
  collectives transpose as under ``pmap``: each device's gradient of the
  global loss, averaged over devices, is the gradient of the single-device loss
  (the recipe of :mod:`mpo_jax.losses.vmpo`). Optimiser, gradient clipping and
  dual updates are then identical on every device. Observation statistics
  merge all devices' envs.

With ``devices=1`` every function here is the identity and nothing is wrapped, so
the single-device program is exactly the one without this module.

Multi-host: :func:`initialize_distributed` calls ``jax.distributed.initialize``
(coordinator address, process count and id from CLI flags or the environment)
before anything touches a device; the mesh then spans every process's devices.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mpo_jax.envs.core import VecEnvState
from mpo_jax.envs.wrappers import VecEnv
from mpo_jax.running_stats import update_stats

AXIS = "data"

__all__ = [
    "AXIS",
    "DataParallel",
    "distributed_kwargs",
    "initialize_distributed",
    "resolve_devices",
]


def resolve_devices(requested: int) -> int:
    """The device count a run uses: ``requested``, or all devices when it is 0.

    Raises:
      ValueError: ``requested`` is negative or exceeds the devices JAX sees.
    """
    available = jax.device_count()
    if isinstance(requested, bool) or not isinstance(requested, (int, np.integer)) or requested < 0:
        raise ValueError(f"devices={requested!r} is invalid; allowed: 0 (all {available}) or 1 .. {available}")
    if requested > available:
        raise ValueError(
            f"devices={requested} but JAX sees only {available} device(s) "
            f"({jax.devices()[0].platform}); allowed: 0 (all) or 1 .. {available}"
        )
    n = available if requested == 0 else int(requested)
    if jax.process_count() > 1 and n != available:
        raise ValueError(
            f"devices={requested}: a multi-process run ({jax.process_count()} processes) must use all "
            f"{available} devices; set devices=0"
        )
    return n


class DataParallel:
    """The collectives a trainer's per-device program needs, on a 1-D ``"data"`` mesh.

    With ``num_devices == 1`` (``sharded`` False) every method is the identity (or
    the plain call) and :meth:`jit_chunk` / :meth:`jit_init` are plain ``jax.jit``.

    Args:
      num_devices: ``N >= 1``; the first ``N`` of ``jax.devices()`` form the mesh.
    """

    def __init__(self, num_devices: int = 1):
        if isinstance(num_devices, bool) or not isinstance(num_devices, (int, np.integer)) or num_devices < 1:
            raise ValueError(f"devices={num_devices!r} is invalid; allowed: an int >= 1")
        self.num_devices = int(num_devices)
        self.sharded = self.num_devices > 1
        self.axis_name = AXIS if self.sharded else None
        self._mesh = None
        if self.sharded:
            resolve_devices(self.num_devices)  # raises for too many devices

    @property
    def mesh(self) -> Mesh | None:
        if self.sharded and self._mesh is None:
            devices = np.asarray(jax.devices()[: self.num_devices])
            self._mesh = Mesh(devices, (AXIS,))
        return self._mesh

    # ---- checks (host side, before anything compiles) -------------------------------------------

    def check_split(self, value: int, name: str, what: str = "") -> None:
        """Raises ``ValueError`` unless ``value`` splits evenly over the devices."""
        if self.sharded and value % self.num_devices:
            lo = (value // self.num_devices) * self.num_devices
            hint = f"{lo} or {lo + self.num_devices}" if lo else f"{self.num_devices}"
            raise ValueError(
                f"{name}={value}{what} does not split over devices={self.num_devices}; "
                f"allowed: a multiple of {self.num_devices} (e.g. {hint})"
            )

    # ---- inside the per-device program ---------------------------------------------------------

    def index(self) -> jax.Array | int:
        """This device's position ``d`` on the mesh axis (0 when unsharded)."""
        return jax.lax.axis_index(AXIS) if self.sharded else 0

    def pmean(self, tree: Any) -> Any:
        """Mean over devices of per-device values (each a mean of an equal share)."""
        return jax.lax.pmean(tree, AXIS) if self.sharded else tree

    def psum(self, tree: Any) -> Any:
        return jax.lax.psum(tree, AXIS) if self.sharded else tree

    def all_gather(self, tree: Any, axis: int = 0) -> Any:
        """Concatenates the devices' shares along ``axis`` (device 0 first)."""
        if not self.sharded:
            return tree
        return jax.tree.map(lambda x: jax.lax.all_gather(x, AXIS, axis=axis, tiled=True), tree)

    def local_slice(self, tree: Any, axis: int = 0) -> Any:
        """This device's contiguous ``1/N`` share of globally-shaped arrays along ``axis``."""
        if not self.sharded:
            return tree

        def take(x):
            size = x.shape[axis] // self.num_devices
            return jax.lax.dynamic_slice_in_dim(x, self.index() * size, size, axis)

        return jax.tree.map(take, tree)

    def sample_global(self, sampler: Callable[..., Any], key: jax.Array, *args: Any,
                      in_axis: int = 0, out_axis: int = 0) -> Any:
        """``sampler(key, *args)`` as the single-device program draws it, rows of this device.

        ``sampler`` must treat rows independently (its noise depending only on the
        key and the shapes, as every ``jax.random`` sampler does). Each array in
        ``args`` holds this device's rows along ``in_axis``; it is placed at the
        device's offset in a zero array of the global shape, ``sampler`` runs on
        that, and the device's rows of the result along ``out_axis`` come back.
        The other devices' rows are zeros here, which changes nothing for them.
        """
        if not self.sharded:
            return sampler(key, *args)

        def pad(x):
            shape = list(x.shape)
            size = shape[in_axis]
            shape[in_axis] = size * self.num_devices
            zeros = jnp.zeros(shape, x.dtype)
            return jax.lax.dynamic_update_slice_in_dim(zeros, x, self.index() * size, in_axis)

        out = sampler(key, *jax.tree.map(pad, args))
        return self.local_slice(out, out_axis)

    def local_env(self, env: VecEnv) -> VecEnv:
        """The env batch one device steps: ``env`` itself when unsharded."""
        if not self.sharded:
            return env
        if not isinstance(env, VecEnv):
            raise ValueError(f"devices={self.num_devices} needs a mpo_jax.envs.VecEnv, got {type(env).__name__}")
        self.check_split(env.num_envs, "num_envs")
        return _LocalVecEnv(env, self.num_devices)

    # ---- partitioning of the train state -------------------------------------------------------

    def named(self, specs: Any) -> Any:
        """A tree of ``PartitionSpec`` as ``NamedSharding`` on the mesh."""
        return jax.tree.map(lambda s: NamedSharding(self.mesh, s), specs,
                            is_leaf=lambda x: isinstance(x, P))

    def jit_init(self, init: Callable, specs_fn: Callable[[Any], Any]) -> Callable:
        """``jax.jit(init)``; sharded, its output is laid out by ``specs_fn(state)``.

        The init itself runs as one global program (XLA partitions it), so its
        result is by construction the single-device one.
        """
        if not self.sharded:
            return jax.jit(init)

        def placed(key):
            state = init(key)
            return jax.lax.with_sharding_constraint(state, self.named(specs_fn(state)))

        return jax.jit(placed)

    def jit_chunk(self, chunk: Callable, specs_fn: Callable[[Any], Any]) -> Callable:
        """``chunk: state -> (state, metrics)`` as a jitted per-device program.

        ``specs_fn(state)`` gives each state leaf's ``PartitionSpec`` (``P()`` for
        replicated leaves); metrics and replicated leaves must be equal on every
        device (reduced over devices; not type-checked, see the module docstring).
        The state argument is donated.
        """
        if not self.sharded:
            return jax.jit(chunk, donate_argnums=0)

        def sharded(state):
            specs = specs_fn(state)
            mapped = jax.shard_map(chunk, mesh=self.mesh, in_specs=(specs,), out_specs=(specs, P()),
                                   check_vma=False)
            return mapped(state)

        return jax.jit(sharded, donate_argnums=0)

    def state_sharding(self, specs_fn: Callable[[Any], Any]) -> Callable[[Any], Any] | None:
        """``abstract_state -> tree of NamedSharding`` (for restoring a checkpoint
        straight into the sharded layout), or None when unsharded."""
        if not self.sharded:
            return None
        return lambda state: self.named(specs_fn(state))


def replicated(tree: Any) -> Any:
    """``P()`` for every leaf of ``tree``."""
    return jax.tree.map(lambda _: P(), tree)


def env_state_specs(state: VecEnvState) -> VecEnvState:
    """Partition specs of a :class:`VecEnvState`: per-env leaves split along their
    leading env axis, the statistics and the reset key replicated."""
    split = lambda tree: jax.tree.map(lambda _: P(AXIS), tree)
    return VecEnvState(
        task_state=split(state.task_state),
        obs=P(AXIS),
        episode_return=P(AXIS),
        episode_length=P(AXIS),
        obs_stats=replicated(state.obs_stats),
        key=P(),
        reset_cache=split(state.reset_cache),
    )


class _LocalVecEnv(VecEnv):
    """One device's ``E_l`` envs of a global :class:`VecEnv`, inside ``shard_map``.

    Same task and settings as the global env; two differences make it step
    exactly like its rows of the global env: fresh resets split the replicated key
    into the *global* number of env keys and keep this device's, and the running
    observation statistics merge the observations acted on by all devices.
    """

    def __init__(self, env: VecEnv, num_devices: int):
        self.__dict__.update(vars(env))
        self.global_num_envs = env.num_envs
        self.num_envs = env.num_envs // num_devices
        self._merge_stats = env.normalize_observations
        self.normalize_observations = False  # VecEnv.step leaves the stats to us

    def __repr__(self) -> str:
        return f"_LocalVecEnv({self.num_envs} of {self.global_num_envs} envs of {self.spec.name!r})"

    def tiled(self, copies: int) -> "_LocalVecEnv":
        wide = super().tiled(copies)
        wide.global_num_envs = self.global_num_envs * int(copies)
        return wide

    def _reset_tasks(self, key: jax.Array) -> tuple[Any, jax.Array]:
        keys = jax.random.split(key, self.global_num_envs)
        keys = jax.lax.dynamic_slice_in_dim(keys, jax.lax.axis_index(AXIS) * self.num_envs, self.num_envs)
        task_state, obs = jax.vmap(self.task.reset)(keys)
        return task_state, jnp.asarray(obs, jnp.float32)

    def step(self, state: VecEnvState, action: jax.Array):
        new_state, transition = super().step(state, action)
        if self._merge_stats:
            stats = update_stats(state.obs_stats, transition.obs, axis_name=AXIS)
            new_state = new_state._replace(obs_stats=stats)
        return new_state, transition


# ---- multi-host ------------------------------------------------------------------------------

ENV_COORDINATOR = "MPO_JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "MPO_JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "MPO_JAX_PROCESS_ID"


def _env_int(environ: Mapping[str, str], name: str) -> int | None:
    text = environ.get(name)
    if text is None or not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name}={text!r} is not an integer") from None


def distributed_kwargs(coordinator_address: str | None = None, num_processes: int | None = None,
                       process_id: int | None = None,
                       environ: Mapping[str, str] | None = None) -> dict[str, Any] | None:
    """Arguments for ``jax.distributed.initialize``, or None for a single-process run.

    Each argument falls back to an environment variable
    (``MPO_JAX_COORDINATOR_ADDRESS``, ``MPO_JAX_NUM_PROCESSES``,
    ``MPO_JAX_PROCESS_ID``); a run is multi-process when a coordinator address is
    given or ``num_processes > 1``.

    Raises:
      ValueError: an incomplete or inconsistent set (e.g. a process id without a
        process count, or an id outside ``[0, num_processes)``).
    """
    environ = os.environ if environ is None else environ
    if coordinator_address is None:
        coordinator_address = environ.get(ENV_COORDINATOR) or None
    if num_processes is None:
        num_processes = _env_int(environ, ENV_NUM_PROCESSES)
    if process_id is None:
        process_id = _env_int(environ, ENV_PROCESS_ID)
    if coordinator_address is None and (num_processes is None or num_processes == 1):
        if process_id not in (None, 0):
            raise ValueError(f"process id {process_id} given without a coordinator address and a process count")
        return None
    missing = [name for name, value in (("coordinator address", coordinator_address),
                                        ("number of processes", num_processes),
                                        ("process id", process_id)) if value is None]
    if missing:
        raise ValueError(
            f"a multi-process run needs a coordinator address, the number of processes and this "
            f"process's id; missing: {', '.join(missing)} (flags --coordinator/--num-processes/"
            f"--process-id or {ENV_COORDINATOR}/{ENV_NUM_PROCESSES}/{ENV_PROCESS_ID})"
        )
    if num_processes < 1:
        raise ValueError(f"number of processes {num_processes} is invalid; allowed: >= 1")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} is invalid; allowed: 0 .. {num_processes - 1}")
    return {"coordinator_address": str(coordinator_address), "num_processes": int(num_processes),
            "process_id": int(process_id)}


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None,
                           environ: Mapping[str, str] | None = None) -> dict[str, Any] | None:
    """Calls ``jax.distributed.initialize`` for a multi-process run (see
    :func:`distributed_kwargs`); must run before anything uses a device.

    Returns:
      the arguments passed, or None (single process, nothing called).
    """
    kwargs = distributed_kwargs(coordinator_address, num_processes, process_id, environ)
    if kwargs is not None:
        jax.distributed.initialize(**kwargs)
    return kwargs
