"""V-MPO's recurrent core (``core="lstm"``): the network, its state, and the two unrolls.

Legend: ``T`` steps of a rollout segment, ``E`` envs, ``H`` the LSTM size, ``P`` the
width of the previous-action input (``A`` action dims, or ``K`` discrete actions).

The network (:class:`RecurrentVMPONet`, the paper's Fig. 5b without the pixel encoder):
the observation goes through an MLP torso, its features together with the previous
action and the previous reward through an LSTM cell, and the policy and value heads
read the LSTM's output.

The recurrent state (:class:`CoreState`) is the LSTM carry plus the previous action
and reward, one row per env, all of it what the *next* step's network call takes. It
lives in the train state beside the env state, is carried across iterations and
chunks (and so saved in checkpoints), and is set to zeros where an episode ended
(:func:`advance`), which is where the env auto-resets: the first step of every
episode starts from the same all-zero state as a fresh env.

Acting and learning see the same computation. A rollout segment keeps the core state
it started from (``TrainState.core_state`` before the rollout); the learner runs the
network over the segment again from that state with the same resets at episode
boundaries (:func:`learner_unroll`), so with the acting parameters it reproduces the
acting outputs. The bootstrap value of a step, ``V(next_obs_t)``, is the network
applied to the pre-reset observation with the carry that step produced (before any
reset) and that step's action and reward: one extra, batched cell call per step.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mpo_jax.networks import LayerNormMLP
from mpo_jax.agents.vmpo.networks import build_heads, policy_output, value_output
from mpo_jax.envs.evaluation import evaluate_episodes


class CoreState(NamedTuple):
    """The recurrent state of ``E`` envs (leading axis ``E`` on every leaf).

    Attributes:
      lstm: the LSTM carry ``(c, h)``, each ``[E, H]`` float32.
      prev_action: ``[E, P]`` the previous action as the network reads it: the
        Gaussian sample clipped to ``[-1, 1]``, or the one-hot discrete action.
      prev_reward: ``[E]`` the previous reward (raw, as the env gave it).
    """

    lstm: tuple
    prev_action: jax.Array
    prev_reward: jax.Array


def zero_core(num_envs: int, lstm_size: int, action_width: int) -> CoreState:
    """The state of envs at an episode start: everything zero."""
    zeros = jnp.zeros((num_envs, lstm_size), jnp.float32)
    return CoreState((zeros, zeros), jnp.zeros((num_envs, action_width), jnp.float32),
                     jnp.zeros((num_envs,), jnp.float32))


def encode_action(action: jax.Array, discrete: bool, width: int) -> jax.Array:
    """An agent action as the network's previous-action input ``[..., P]``."""
    if discrete:
        return jax.nn.one_hot(action, width, dtype=jnp.float32)
    return jnp.clip(action, -1.0, 1.0).astype(jnp.float32)


def reset_where(done: jax.Array, tree: Any) -> Any:
    """``tree`` (leaves ``[E, ...]``) with the rows of the envs where ``done`` zeroed."""

    def zero(x):
        mask = jnp.reshape(done > 0.5, done.shape + (1,) * (x.ndim - done.ndim))
        return jnp.where(mask, jnp.zeros_like(x), x)

    return jax.tree.map(zero, tree)


def advance(lstm_carry, action_input: jax.Array, reward: jax.Array, done: jax.Array) -> CoreState:
    """The core state after a step: the new carry, this step's action and reward, all
    reset to zeros where the episode ended (the env has auto-reset there)."""
    return reset_where(done, CoreState(lstm_carry, action_input, reward.astype(jnp.float32)))


class RecurrentVMPONet(nn.Module):
    """MLP torso -> LSTM (with the previous action and reward) -> policy and value heads.

    The policy head is :class:`~mpo_jax.agents.vmpo.networks.VMPONet`'s (``(mean, std)``
    or ``logits``, the same names and initialisation); the value head is the Dense
    layer named ``head`` with ``num_tasks`` outputs (PopArt rescales it), and the
    value is ``[...]`` for one task, ``[..., num_tasks]`` for several.
    """

    discrete: bool
    num_outputs: int
    hidden_sizes: Sequence[int]
    lstm_size: int
    activation: str
    init_std: float
    min_std: float
    tanh_mean: bool = True
    num_tasks: int = 1

    def setup(self):
        self.torso = LayerNormMLP(self.hidden_sizes, self.activation)
        self.core = nn.OptimizedLSTMCell(self.lstm_size)
        build_heads(self)

    def features(self, obs):
        """Torso features ``[..., F]`` of normalised observations (no recurrence)."""
        return self.torso(obs)

    def core_step(self, carry, features, prev_action, prev_reward):
        """One LSTM step: ``(carry, h)`` from the torso features and the previous action/reward."""
        x = jnp.concatenate([features, prev_action, prev_reward[..., None]], axis=-1)
        return self.core(carry, x)

    def heads(self, h):
        """``(policy_out, value)`` of LSTM outputs ``h [..., H]``."""
        return policy_output(self, h), value_output(self, h)

    def __call__(self, core: CoreState, obs):
        """One acting step: ``(policy_out, value, new_lstm_carry)`` (the carry before any reset)."""
        carry, h = self.core_step(core.lstm, self.features(obs), core.prev_action, core.prev_reward)
        policy, value = self.heads(h)
        return policy, value, carry


class LearnerOutputs(NamedTuple):
    """What :func:`learner_unroll` returns, all ``[T, E, ...]``."""

    policy: Any  # policy outputs at each step
    value: jax.Array  # value (normalised when PopArt is on) at each step
    carry: tuple  # the LSTM carry each step produced, before any reset


def learner_unroll(net: RecurrentVMPONet, params, core0: CoreState, obs: jax.Array, action_input: jax.Array,
                   reward: jax.Array, done: jax.Array) -> LearnerOutputs:
    """The network over a segment, from the core state ``core0`` it started from.

    Args:
      net, params: the network and the parameters to run it with.
      core0: the core state at the segment's first step (leaves ``[E, ...]``).
      obs: ``[T, E, O]`` normalised observations the segment acted on.
      action_input: ``[T, E, P]`` its actions as the network reads them (:func:`encode_action`).
      reward: ``[T, E]`` its rewards; ``done``: ``[T, E]`` where its episodes ended.

    Returns:
      :class:`LearnerOutputs`: the same outputs acting produced with these parameters.
    """
    features = net.apply(params, obs, method=RecurrentVMPONet.features)  # batched over T x E

    def step(core, inputs):
        f, a, r, d = inputs
        carry, h = net.apply(params, core.lstm, f, core.prev_action, core.prev_reward,
                             method=RecurrentVMPONet.core_step)
        return advance(carry, a, r, d), (h, carry)

    _, (h, carries) = jax.lax.scan(step, core0, (features, action_input, reward, done))
    policy, value = net.apply(params, h, method=RecurrentVMPONet.heads)
    return LearnerOutputs(policy, value, carries)


def bootstrap_values(net: RecurrentVMPONet, params, carries, next_obs: jax.Array, action_input: jax.Array,
                     reward: jax.Array) -> jax.Array:
    """``V(next_obs_t)`` for every step of a segment (``[T, E]``, or ``[T, E, n]``): the
    cell applied once more to the pre-reset observation, with the carry step ``t``
    produced and step ``t``'s action and reward (no reset: a time-out bootstraps from
    the episode it ends). One batched call, no scan."""
    features = net.apply(params, next_obs, method=RecurrentVMPONet.features)
    _, h = net.apply(params, carries, features, action_input, reward, method=RecurrentVMPONet.core_step)
    return net.apply(params, h, method=RecurrentVMPONet.heads)[1]


def evaluate_recurrent(env, act: Callable[[CoreState, jax.Array, jax.Array], tuple[jax.Array, Any, jax.Array]],
                       core0: CoreState, key: jax.Array, copies: int | None = None) -> dict[str, jax.Array]:
    """:func:`mpo_jax.envs.evaluate_episodes` for a recurrent policy: the first episode of
    every env of ``env`` (reset with the same key split), the policy carrying its own core
    state from ``core0`` (zeros), reset where an episode ends.

    ``act(core, raw_obs [E, O], key) -> (env_action, lstm_carry, action_input)``; with
    ``copies`` (see ``evaluate_episodes``) every batch, ``core0`` included, has
    ``copies * E`` rows.
    """
    def act_fn(obs, step_key, core):
        env_action, lstm, action_input = act(core, obs, step_key)
        return env_action, (lstm, action_input)

    def observe(pending, transition):
        lstm, action_input = pending
        return advance(lstm, action_input, transition.reward, transition.done)

    return evaluate_episodes(env, act_fn, key, policy_state=core0, observe=observe, copies=copies)
