"""MuJoCo Playground DM Control Suite tasks as unbatched tasks.

``mujoco_playground`` is imported only when a ``dmc:`` task is built. The task
is loaded with ``config_overrides={"impl": impl}``: ``"jax"`` (the default here)
makes every step pure MJX, so it compiles into the caller's XLA program on any
backend; ``"warp"`` (Playground's own default) uses MuJoCo Warp kernels and
needs an NVIDIA GPU.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from mpo_jax.envs.brax_adapter import action_bounds, flat_obs_size

IMPLS = ("jax", "warp")


def check_warp_usable(task: str) -> None:
    """Raises ValueError unless ``impl="warp"`` can run here: MJX's Warp backend runs
    MuJoCo Warp kernels (the ``warp-lang`` package) on an NVIDIA GPU. Without this
    check the first step fails deep inside the rollout with a broadcasting error."""
    import importlib.util

    problems = []
    if jax.default_backend() != "gpu":
        problems.append(f"JAX's backend here is {jax.default_backend()!r}")
    if importlib.util.find_spec("warp") is None:
        problems.append("the warp-lang package is not installed")
    if problems:
        raise ValueError(f"{task}: impl='warp' needs an NVIDIA GPU and warp-lang, but {' and '.join(problems)}; "
                         "allowed here: impl=jax (pure MJX, the default)")


def dmc_env_names() -> list[str]:
    """Names of the Playground DM Control Suite tasks (imports mujoco_playground)."""
    from mujoco_playground import dm_control_suite

    return sorted(dm_control_suite.ALL_ENVS)


class PlaygroundTask:
    """One Playground ``MjxEnv`` behind the ``core.Task`` protocol.

    The inner state is Playground's ``State``. DM Control tasks never terminate
    early (their ``done`` only flags NaNs in the physics); it is treated as a
    termination so a diverged env is reset with discount 0.
    """

    discrete = False
    num_actions = None
    default_reset_mode = "cached"

    def __init__(self, env_name: str, *, impl: str = "jax", **config_overrides):
        """Args:
          env_name: a name from :func:`dmc_env_names`, e.g. ``"CartpoleBalance"``.
          impl: ``"jax"`` or ``"warp"``.
          **config_overrides: extra Playground config overrides (flattened keys,
            e.g. ``ctrl_dt=0.02``).
        """
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        if impl == "warp":
            check_warp_usable(f"dmc:{env_name}")
        from mujoco_playground import registry

        overrides = {"impl": impl, **config_overrides}
        try:
            self.env = registry.load(env_name, config_overrides=overrides)
        except (KeyError, AttributeError, TypeError) as err:
            raise ValueError(f"dmc:{env_name}: bad config overrides {overrides}: {err}") from err
        self.name = f"dmc:{env_name}"
        self.impl = impl
        abstract = jax.eval_shape(self.env.reset, jax.random.PRNGKey(0))
        self.obs_size = flat_obs_size(abstract.obs, self.name)
        self.action_size = int(self.env.action_size)
        mj_model = self.env.mj_model
        self.action_low, self.action_high = action_bounds(
            mj_model.actuator_ctrlrange, mj_model.actuator_ctrllimited, self.action_size
        )
        config = getattr(self.env, "_config", None)
        self.default_episode_length = int(getattr(config, "episode_length", 1000))

    def reset(self, key: jax.Array):
        state = self.env.reset(key)
        return state, state.obs

    def step(self, state: Any, action: jax.Array):
        state = self.env.step(state, action)
        return state, state.obs, jnp.asarray(state.reward, jnp.float32), state.done > 0.5
