"""TRPO / natural-policy-gradient trainer: one jitted program per chunk of iterations.

One ``iteration`` (Schulman et al. 2015, Algorithm "single path" with the
practical steps of Appendix C; labels (T1)-(T6) refer to :mod:`mpo_jax.losses.trpo` and
:mod:`mpo_jax.agents.trpo.natural_gradient`):

* ``rollout``      - ``unroll_length`` vmapped env steps with the current policy
* ``advantages``   - GAE(gamma, lambda) with the value network before its fit,
                     standardised; value targets ``A + V`` (TD(lambda) returns)
* ``policy_step``  - on the flat policy parameters: gradient of the surrogate (T1),
                     conjugate gradient on Fisher-vector products of the mean KL
                     (T3, T4), the step scaled to the trust region (T5), and the
                     vectorised backtracking line search (T6) unless
                     ``line_search=False`` (natural policy gradient)
* ``value_fit``    - ``value_epochs`` x ``value_minibatches`` Adam steps of value
                     regression on the targets, with its own optimiser
* ``train_chunk``  - ``lax.scan`` over ``iterations_per_chunk`` iterations, jitted

The policy and the value function are separate networks
(:class:`mpo_jax.networks.GaussianPolicy` with a tanh mean, or
:class:`mpo_jax.networks.CategoricalPolicy`; :class:`mpo_jax.networks.ValueNet`),
so the Fisher matrix involves only the policy's parameters.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from mpo_jax import rollout as rollout_lib
from mpo_jax.agents.base import Trainer
from mpo_jax.agents.policy_ops import evaluate_policy, make_policy_ops
from mpo_jax.agents.trpo import natural_gradient
from mpo_jax.agents.trpo.config import TRPOConfig
from mpo_jax.envs import VecEnv
from mpo_jax.losses import returns as returns_lib
from mpo_jax.losses import trpo as trpo_losses
from mpo_jax.losses import vmpo as vmpo_losses
from mpo_jax.networks import CategoricalPolicy, GaussianPolicy, ValueNet
from mpo_jax.running_stats import normalize


class TrainState(NamedTuple):
    policy_params: Any
    value_params: Any
    value_opt_state: Any
    env_state: Any
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    last_episode_return: jax.Array


def make_trainer(config: TRPOConfig, env: VecEnv, eval_env: VecEnv) -> Trainer:
    """Builds the pure functions of a TRPO (or NPG, ``line_search=False``) run on ``env``."""
    spec = env.spec
    config.validate_for_env(env.num_envs)
    discrete = spec.discrete
    batch_size = env.num_envs * config.unroll_length
    minibatch_size = batch_size // config.value_minibatches

    if discrete:
        policy_net = CategoricalPolicy(spec.num_actions, config.policy_hidden_sizes, config.activation)
    else:
        policy_net = GaussianPolicy(spec.action_size, config.policy_hidden_sizes, config.activation,
                                    config.init_std, config.min_std)
    value_net = ValueNet(config.value_hidden_sizes, config.activation)
    value_optimizer = optax.chain(optax.clip_by_global_norm(config.value_grad_norm_clip),
                                  optax.adam(config.value_learning_rate))
    ops = make_policy_ops(spec)
    to_env_action, log_prob, sample = ops.to_env_action, ops.log_prob, ops.sample

    def mean_kl(old_out, policy_out):
        if discrete:
            return trpo_losses.categorical_mean_kl(old_out, policy_out)
        return trpo_losses.gaussian_mean_kl(*old_out, *policy_out)

    def rollout(state: TrainState, key):
        def act_fn(env_state, step_key):
            policy_out = policy_net.apply(state.policy_params, normalize(env_state.obs_stats, env_state.obs))
            action = sample(policy_out, step_key)
            # The behaviour log-probability, under the statistics in force at this
            # step; the learner normalises with the end-of-rollout statistics, so
            # its "old" policy differs slightly, and the surrogate's ratio uses this.
            return action, to_env_action(action), log_prob(policy_out, action)

        return rollout_lib.unroll(env, act_fn, state.env_state, key, config.unroll_length)

    def policy_step(policy_params, obs, action, behaviour_log_prob, adv):
        """(T1)-(T6) on one batch; returns the new policy params and metrics.

        The surrogate's importance ratio is against the log-probabilities the
        actions were sampled with (``behaviour_log_prob``); the trust region (KL
        and Fisher) is around the current policy on the learner's observations.
        The two differ only by the drift of the observation statistics within
        the rollout, which this keeps out of the gradient's bias.
        """
        flat0, unravel = ravel_pytree(policy_params)
        old_out = jax.lax.stop_gradient(policy_net.apply(policy_params, obs))

        def loss_and_kl(flat):
            out = policy_net.apply(unravel(flat), obs)
            surrogate = trpo_losses.surrogate_loss(log_prob(out, action), behaviour_log_prob, adv)[0]
            return surrogate, mean_kl(old_out, out)

        new_flat, e = natural_gradient.trpo_update(
            loss_and_kl, flat0, max_kl=config.max_kl, cg_iters=config.cg_iters, cg_damping=config.cg_damping,
            cg_residual_tol=config.cg_residual_tol, backtrack_ratio=config.backtrack_ratio,
            line_search_tries=config.line_search_tries, line_search=config.line_search,
        )
        metrics = {
            "trpo/kl": e.kl,
            "trpo/surrogate_gain": e.loss_before - e.loss_after,
            "trpo/expected_gain": e.expected_gain,
            "trpo/line_search_fraction": e.fraction,
            "trpo/cg_residual": e.cg_residual,
            "trpo/step_scale": e.beta,
        }
        return unravel(new_flat), metrics

    def value_sgd_step(carry, mb):
        value_params, opt_state = carry
        obs, targets = mb

        def loss(p):
            return vmpo_losses.value_loss(value_net.apply(p, obs), targets)[0]

        value_loss, grads = jax.value_and_grad(loss)(value_params)
        updates, opt_state = value_optimizer.update(grads, opt_state, value_params)
        return (optax.apply_updates(value_params, updates), opt_state), value_loss

    def iteration(state: TrainState, _):
        key, rollout_key, perm_key = jax.random.split(state.key, 3)
        env_state, data, episodes = rollout(state, rollout_key)
        obs_stats = env_state.obs_stats
        obs = normalize(obs_stats, data.obs)
        next_obs = normalize(obs_stats, data.next_obs)
        values, v_tp1 = value_net.apply(state.value_params, jnp.stack([obs, next_obs]))  # 2 x [T, E], one call
        adv = returns_lib.gae_advantages(data.reward * config.reward_scale, data.discount, data.done,
                                         values, v_tp1, config.discount, config.gae_lambda)
        targets = adv + values
        flat = lambda x: x.reshape((batch_size,) + x.shape[2:])
        obs_b, action_b, adv_b, targets_b = flat(obs), flat(data.action), flat(adv), flat(targets)
        policy_adv = returns_lib.standardize(adv_b) if config.standardize_advantages else adv_b

        policy_params, metrics = policy_step(state.policy_params, obs_b, action_b, flat(data.aux), policy_adv)

        def epoch(carry, k):
            perm = jax.random.permutation(k, batch_size)
            shuffled = jax.tree.map(
                lambda x: x[perm].reshape((config.value_minibatches, minibatch_size) + x.shape[1:]),
                (obs_b, targets_b),
            )
            return jax.lax.scan(value_sgd_step, carry, shuffled)

        (value_params, value_opt_state), value_losses = jax.lax.scan(
            epoch, (state.value_params, state.value_opt_state), jax.random.split(perm_key, config.value_epochs))
        metrics["loss/value"] = jnp.mean(value_losses)
        metrics["value/mean"] = jnp.mean(values)
        metrics["trpo/advantage_std"] = jnp.std(adv_b)
        if not discrete:
            metrics["policy/std_mean"] = jnp.mean(policy_net.apply(policy_params, obs_b)[1])
        metrics.update(rollout_lib.iteration_episode_metrics(episodes))
        state = state._replace(
            policy_params=policy_params, value_params=value_params, value_opt_state=value_opt_state,
            env_state=env_state, key=key, env_steps=state.env_steps + batch_size, iteration=state.iteration + 1,
        )
        return state, metrics

    def train_chunk(state: TrainState):
        state, metrics = jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)
        metrics, last = rollout_lib.chunk_metrics(metrics, state.last_episode_return)
        return state._replace(last_episode_return=last), metrics

    def init(key):
        key, policy_key, value_key, env_key = jax.random.split(key, 4)
        dummy = jnp.zeros((1, spec.obs_size), jnp.float32)
        policy_params = policy_net.init(policy_key, dummy)
        value_params = value_net.init(value_key, dummy)
        return TrainState(
            policy_params=policy_params,
            value_params=value_params,
            value_opt_state=value_optimizer.init(value_params),
            env_state=env.reset(env_key),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            last_episode_return=jnp.zeros((), jnp.float32),
        )

    def evaluate(state: TrainState, key):
        policy_fn = lambda obs: policy_net.apply(state.policy_params, obs)
        return evaluate_policy(eval_env, ops, policy_fn, state.env_state.obs_stats, key)

    return Trainer(
        init=jax.jit(init),
        train_chunk=jax.jit(train_chunk, donate_argnums=0),
        evaluate=jax.jit(evaluate),
        env_steps_per_chunk=config.iterations_per_chunk * batch_size,
        spec=spec,
        internals={"policy_step": policy_step, "rollout": rollout, "policy_apply": policy_net.apply,
                   "log_prob": log_prob},
    )
