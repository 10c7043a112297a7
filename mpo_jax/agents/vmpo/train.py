"""V-MPO trainer: on-policy rollout, n-step advantages, top-k E-step and KL-constrained M-step.

The whole training step lives in :func:`make_trainer`:

* ``rollout``     - ``unroll_length`` vmapped env steps with actions from the
                    old ("target") policy, which is also what the KL bounds refer to
* ``targets``     - n-step bootstrapped returns ``G`` and advantages ``A = G - V``
                    (time-limit truncations bootstrap from the pre-reset observation)
* ``losses``      - value regression; E-step on the top ``top_fraction`` of the
                    minibatch's advantages with the temperature dual
                    (:func:`mpo_jax.losses.vmpo.temperature_loss`); M-step: weighted
                    log-likelihood plus the Lagrangian of KL(pi_old || pi)
                    (decoupled mean / std for Gaussians, one constraint for categoricals)
* ``sgd_step``    - one optax step for the network and one for the duals; the old
                    policy is refreshed every ``target_update_period`` SGD steps
* ``iteration``   - rollout -> targets -> ``num_epochs`` x ``num_minibatches`` SGD steps
* ``train_chunk`` - ``lax.scan`` over ``iterations_per_chunk`` iterations, jitted

Advantages are computed once per iteration with the value network of that
moment (as PPO-style trainers do), so minibatch epochs reuse them.

Diagnostics (a few reductions per iteration, one policy forward pass per chunk):
``policy/mean_saturated`` (mean components with ``|mean| >= 0.99``, learner
minibatches), ``policy/action_clipped`` (sampled action components outside the
box, rollouts), ``value/explained_variance`` (``1 - Var(G - V) / Var(G)`` on each
iteration's batch, before its SGD steps), ``policy/kl_chunk`` (KL(pi at the
chunk's start || pi at its end), mean over the chunk's last rollout's states,
summed over action dimensions) and ``policy/mean_shift_chunk`` (the RMS change of
the mean over the same states). ``evaluate`` also reports
``eval/sampled_return_mean`` / ``_std`` (``sampled_eval``): the same resets with
sampled actions, beside the policy mean's ``eval/return_mean``.

``devices=N > 1`` runs ``train_chunk`` as a ``shard_map`` program over ``N``
devices (:mod:`mpo_jax.parallel`): each device steps ``E / N`` envs and computes
their targets and advantages; the iteration's batch is then gathered (once) so
that the global permutation gives every device its ``1 / N`` share of each
minibatch, exactly the samples the single-device run would put there. The
losses' means, sums and the top-k selection run over the global minibatch
(``axis_name``), so the run equals the single-device one to float tolerance.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from mpo_jax import duals as duals_lib
from mpo_jax import parallel
from mpo_jax import rollout as rollout_lib
from mpo_jax.agents.base import Trainer
from mpo_jax.agents.policy_ops import evaluate_policy, make_policy_ops
from mpo_jax.agents.vmpo.config import VMPOConfig
from mpo_jax.envs import VecEnv, evaluate_episodes
from mpo_jax.losses import kl as kl_lib
from mpo_jax.losses import retrace as retrace_lib
from mpo_jax.losses import vmpo as vmpo_losses
from mpo_jax.networks import LayerNormMLP
from mpo_jax.running_stats import normalize


class VMPONet(nn.Module):
    """Policy and value in one module: separate torsos, or one shared torso.

    Returns ``(policy_out, value)`` with ``policy_out = (mean, std)`` for a Gaussian
    policy in ``[-1, 1]`` units or ``logits`` for a categorical one. The value head
    is the Dense layer named ``head`` (PopArt rescales it).
    """

    discrete: bool
    num_outputs: int  # action dims, or number of discrete actions
    policy_hidden_sizes: Sequence[int]
    value_hidden_sizes: Sequence[int]
    shared_torso: bool
    activation: str
    init_std: float
    min_std: float
    tanh_mean: bool = True  # False: a linear mean head (the env clips what leaves the box)

    def setup(self):
        if self.shared_torso:
            self.torso = LayerNormMLP(self.policy_hidden_sizes, self.activation)
        else:
            self.policy_torso = LayerNormMLP(self.policy_hidden_sizes, self.activation)
            self.value_torso = LayerNormMLP(self.value_hidden_sizes, self.activation)
        self.head = nn.Dense(1)
        small = nn.initializers.variance_scaling(1e-2, "fan_in", "uniform")
        if self.discrete:
            self.logits = nn.Dense(self.num_outputs, kernel_init=small)
        else:
            self.mean = nn.Dense(self.num_outputs, kernel_init=small)
            self.std = nn.Dense(self.num_outputs, kernel_init=small)

    def _policy_head(self, h):
        if self.discrete:
            return self.logits(h)
        std = nn.softplus(self.std(h)) * (self.init_std / nn.softplus(0.0)) + self.min_std
        mean = self.mean(h)
        return (jnp.tanh(mean) if self.tanh_mean else mean), std

    def policy(self, obs):
        """The policy output alone: with separate torsos the value torso is not run
        (acting and the old policy's KL term need only this)."""
        return self._policy_head(self.torso(obs) if self.shared_torso else self.policy_torso(obs))

    def value(self, obs):
        return self.head(self.torso(obs) if self.shared_torso else self.value_torso(obs))[..., 0]

    def __call__(self, obs):
        if self.shared_torso:
            h = self.torso(obs)
            return self._policy_head(h), self.head(h)[..., 0]
        return self.policy(obs), self.value(obs)


def saturated_fraction(mean: jax.Array, edge: float = 0.99) -> jax.Array:
    """Fraction of the components of a policy mean (normalised ``[-1, 1]`` units) with
    ``|mean| >= edge``: at the box's edge, where a tanh mean has almost no gradient left."""
    return jnp.mean((jnp.abs(mean) >= edge).astype(jnp.float32))


class PopArtStats(NamedTuple):
    mean: jax.Array
    variance: jax.Array  # tracked directly: second_moment - mean**2 cancels in float32 for large returns
    count: jax.Array  # updates so far (int32): the first ones average exactly

    @property
    def std(self):
        return jnp.sqrt(jnp.maximum(self.variance, 1e-4))


def popart_update(params, popart: PopArtStats, targets: jax.Array, step_size: float, axis_name=None):
    """Moves the value-target statistics and rescales the value head so that the
    denormalised outputs ``v * std + mean`` are unchanged ("preserving outputs
    precisely", van Hasselt et al. 2016, eq. 6-7).

    The paper averages the first and second moments, ``std = sqrt(nu - mu^2)``. In
    float32 that difference loses the variance once ``|mean| >> std`` (targets of
    mean 1e4 and std 5: ``nu ~ 1e8``, whose float32 spacing is 8, so the std came out
    at the 1e-2 floor). Here the mean and the variance are averaged instead, as the
    moments of the same mixture: with ``d = m_batch - m``,

        m'   = m + beta d
        var' = (1 - beta) var + beta var_batch + beta (1 - beta) d^2,

    which equals ``nu' - m'^2`` of the paper's update exactly in real arithmetic, and
    ``var_batch`` is taken about the batch mean.

    Args:
      params: :class:`VMPONet` params whose Dense ``head`` gives the normalised value.
      popart: current statistics.
      targets: value targets of the new batch (any shape).
      step_size: exponential-average rate beta. The t-th update uses
        ``max(beta, 1 / t)``: the first 1 / beta updates are the exact running
        average of the batches seen (the first sets the statistics to its own
        moments), later ones an exponential average over the last ~1 / beta. A
        plain average started from (mean 0, variance 1) would stay near its
        prior for ~1 / beta updates (at beta = 3e-4, mean 4 for targets of 100 after
        150 iterations), i.e. hardly normalise at all.
      axis_name: optional mapped device axis holding equal shares of the targets;
        the batch moments are then those of the global batch.

    Returns:
      ``(params, popart)`` after the update.
    """
    mean = jnp.mean if axis_name is None else (lambda x: jax.lax.pmean(jnp.mean(x), axis_name))
    count = popart.count + 1
    beta = jnp.maximum(step_size, 1.0 / count.astype(popart.mean.dtype))
    batch_mean = mean(targets)
    batch_var = mean(jnp.square(targets - batch_mean))
    delta = batch_mean - popart.mean
    new = PopArtStats(
        popart.mean + beta * delta,
        (1 - beta) * popart.variance + beta * batch_var + beta * (1 - beta) * jnp.square(delta),
        count,
    )
    head = params["params"]["head"]
    head = {
        "kernel": head["kernel"] * (popart.std / new.std),
        "bias": (popart.std * head["bias"] + popart.mean - new.mean) / new.std,
    }
    return dict(params, params=dict(params["params"], head=head)), new


class TrainState(NamedTuple):
    params: Any
    target_params: Any  # the old policy pi_old (its value head is unused)
    duals: Any  # raw duals: dict
    opt_state: Any
    dual_opt_state: Any
    popart: PopArtStats
    env_state: Any
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    sgd_steps: jax.Array
    last_episode_return: jax.Array


def make_trainer(config: VMPOConfig, env: VecEnv, eval_env: VecEnv, devices: int = 1) -> Trainer:
    """Builds the pure functions of a V-MPO run on ``env`` (continuous or discrete actions).

    ``devices``: data-parallel devices (see the module docstring); ``num_envs`` and
    the minibatch size ``num_envs * unroll_length / num_minibatches`` must be
    multiples of it.
    """
    spec = env.spec
    config.validate_for_env(env.num_envs)
    num_envs = env.num_envs
    dp = parallel.DataParallel(devices)
    local_env = dp.local_env(env)  # what one device steps inside train_chunk
    axis = dp.axis_name
    discrete = spec.discrete
    num_outputs = spec.num_actions if discrete else spec.action_size
    batch_size = num_envs * config.unroll_length
    minibatch_size = batch_size // config.num_minibatches
    n_step = config.n_step or config.unroll_length
    dp.check_split(minibatch_size, "minibatch size",
                   f" (num_envs x unroll_length / num_minibatches = {num_envs} x {config.unroll_length} / "
                   f"{config.num_minibatches})")

    net = VMPONet(
        discrete, num_outputs, config.policy_hidden_sizes, config.value_hidden_sizes,
        config.shared_torso, config.activation, config.init_std, config.min_std, config.tanh_mean,
    )
    optimizer = optax.chain(optax.clip_by_global_norm(config.grad_norm_clip), optax.adam(config.learning_rate))
    dual_optimizer = duals_lib.make_dual_optimizer(config.dual_learning_rate, config.dual_parametrization)
    ops = make_policy_ops(spec)
    to_env_action, log_prob, sample = ops.to_env_action, ops.log_prob, ops.sample

    def project(raw):
        return duals_lib.project(raw, config.dual_floor, config.dual_parametrization)

    def explained_variance(values, targets):
        """``1 - Var(G - V) / Var(G)`` over the (global) batch: 1 for a perfect value, 0 for one no
        better than the targets' mean, negative for a worse one. Affine-invariant, so PopArt's
        normalisation does not change it."""
        moments = lambda x: dp.pmean(jnp.stack([jnp.mean(x), jnp.mean(jnp.square(x))]))
        t1, t2 = moments(targets)
        e1, e2 = moments(targets - values)
        return 1.0 - (e2 - jnp.square(e1)) / jnp.maximum(t2 - jnp.square(t1), 1e-8)

    def policy_drift(old_params, new_params, obs):
        """How far the policy moved between two parameter sets, on normalised observations ``obs``
        ``[..., O]`` (this device's): ``policy/kl_chunk`` = mean over states of KL(pi_old || pi_new)
        (summed over action dims), and for Gaussians ``policy/mean_shift_chunk`` = the RMS change of
        the mean (the deterministic action, normalised units)."""
        flat = obs.reshape((-1, obs.shape[-1]))
        old = net.apply(old_params, flat, method=VMPONet.policy)
        new = net.apply(new_params, flat, method=VMPONet.policy)
        if discrete:
            return {"policy/kl_chunk": dp.pmean(jnp.mean(kl_lib.categorical_kl(old, new)))}
        (old_mean, old_std), (new_mean, new_std) = old, new
        return {
            "policy/kl_chunk": dp.pmean(jnp.mean(kl_lib.gaussian_kl(old_mean, old_std, new_mean, new_std))),
            "policy/mean_shift_chunk": jnp.sqrt(dp.pmean(jnp.mean(jnp.square(new_mean - old_mean)))),
        }

    def denormalised_value(params, popart, obs):
        v = net.apply(params, obs, method=VMPONet.value)
        return v * popart.std + popart.mean if config.popart else v

    def rollout(state: TrainState, key):
        def act_fn(env_state, step_key):
            policy_out = net.apply(state.target_params, normalize(env_state.obs_stats, env_state.obs),
                                   method=VMPONet.policy)
            action = dp.sample_global(lambda k, out: sample(out, k), step_key, policy_out)
            return action, to_env_action(action), ()

        return rollout_lib.unroll(local_env, act_fn, state.env_state, key, config.unroll_length)

    def losses(params, raw_duals, target_params, popart, mb):
        obs, action, targets, adv = mb
        policy_out, value = net.apply(params, obs)
        old_out = jax.lax.stop_gradient(net.apply(target_params, obs, method=VMPONet.policy))
        norm_targets = (targets - popart.mean) / popart.std if config.popart else targets
        value_loss, _ = vmpo_losses.value_loss(value, norm_targets, axis_name=axis)

        temperature = project(raw_duals["temperature"])
        temp_loss, e = vmpo_losses.temperature_loss(
            adv, temperature, config.epsilon_eta, config.top_fraction, axis_name=axis
        )
        policy_loss, _ = vmpo_losses.weighted_log_likelihood_loss(
            e.weights, log_prob(policy_out, action), axis_name=axis
        )
        metrics = {}
        if discrete:
            kl_loss, k = vmpo_losses.categorical_kl_constraint(
                old_out, policy_out, project(raw_duals["alpha"]), config.epsilon_alpha, axis_name=axis
            )
            metrics.update({"kl/policy": k.kl, "dual/alpha": k.alpha, "loss/alpha": k.loss_alpha})
        else:
            (old_mean, old_std), (mean, std) = old_out, policy_out
            kl_loss, k = vmpo_losses.gaussian_kl_constraint(
                old_mean, old_std, mean, std, project(raw_duals["alpha_mean"]), project(raw_duals["alpha_std"]),
                config.epsilon_alpha_mean, config.epsilon_alpha_std, config.per_dim_constraining,
                axis_name=axis,
            )
            metrics.update({
                "kl/mean": k.kl_mean, "kl/std": k.kl_std, "dual/alpha_mean": k.alpha_mean,
                "dual/alpha_std": k.alpha_std, "policy/std_mean": dp.pmean(jnp.mean(std)),
                # Mean components at the box's edge (tanh-squashed: almost no gradient left there).
                "policy/mean_saturated": dp.pmean(saturated_fraction(mean)),
            })
        total = config.value_loss_scale * value_loss + temp_loss + policy_loss + kl_loss
        metrics.update({
            "loss/value": value_loss,
            "loss/temperature": temp_loss,
            "loss/policy": policy_loss,
            "loss/kl_constraint": kl_loss,
            "dual/temperature": temperature,
            "vmpo/kl_psi": e.kl_psi,
            "vmpo/advantage_threshold": e.threshold,
            "vmpo/advantage_mean": dp.pmean(jnp.mean(adv)),
            "value/mean": dp.pmean(jnp.mean(value)),
        })
        return total, metrics

    def sgd_step(state: TrainState, mb):
        grad_fn = jax.grad(losses, argnums=(0, 1), has_aux=True)
        (grads, dual_grads), metrics = grad_fn(state.params, state.duals, state.target_params, state.popart, mb)
        # Each device's gradient of the global loss -> the global gradient (mpo_jax.parallel).
        grads, dual_grads = dp.pmean((grads, dual_grads))
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        d_updates, dual_opt_state = dual_optimizer.update(dual_grads, state.dual_opt_state, state.duals)
        duals = optax.apply_updates(state.duals, d_updates)
        sgd_steps = state.sgd_steps + 1
        refresh = (sgd_steps % config.target_update_period) == 0
        target_params = jax.tree.map(lambda t, o: jnp.where(refresh, o, t), state.target_params, params)
        metrics["grad/norm"] = optax.tree.norm(grads)
        return state._replace(params=params, duals=duals, opt_state=opt_state, dual_opt_state=dual_opt_state,
                              target_params=target_params, sgd_steps=sgd_steps), metrics

    def iteration(state: TrainState):
        """One rollout and its SGD steps: ``state -> (state, (metrics, obs))``, ``obs`` the rollout's
        normalised observations ``[T, E / N, O]`` (this device's envs)."""
        key, rollout_key, perm_key = jax.random.split(state.key, 3)
        env_state, data, episodes = rollout(state, rollout_key)
        obs_stats = env_state.obs_stats
        obs = normalize(obs_stats, data.obs)
        next_obs = normalize(obs_stats, data.next_obs)
        # V(s_t) and V(s_t+1) in one network call: [2, T, E].
        values, v_tp1 = denormalised_value(state.params, state.popart, jnp.stack([obs, next_obs]))
        targets = retrace_lib.n_step_targets(
            data.reward * config.reward_scale, data.discount, data.done, v_tp1, config.discount, n_step
        )
        adv = vmpo_losses.advantages(targets, values)
        params, popart = state.params, state.popart
        if config.popart:
            params, popart = popart_update(params, popart, targets, config.popart_step_size, axis_name=axis)
        flat = lambda x: x.reshape((batch_size,) + x.shape[2:])
        # [T, E / N] per device -> the global [T, E] (device-major env order), flattened
        # as the single-device run flattens it.
        batch = jax.tree.map(flat, dp.all_gather((obs, data.action, targets, adv), axis=1))
        state = state._replace(
            key=key, env_state=env_state, params=params, popart=popart,
            env_steps=state.env_steps + batch_size, iteration=state.iteration + 1,
        )

        def epoch(state, k):
            perm = jax.random.permutation(k, batch_size)
            shuffled = jax.tree.map(
                lambda x: x[perm].reshape((config.num_minibatches, minibatch_size) + x.shape[1:]), batch
            )
            # This device's share of every minibatch (all of it when unsharded).
            return jax.lax.scan(sgd_step, state, dp.local_slice(shuffled, axis=1))

        state, metrics = jax.lax.scan(epoch, state, jax.random.split(perm_key, config.num_epochs))
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics.update(rollout_lib.iteration_episode_metrics(dp.psum(episodes)))
        # Diagnostics of this iteration's batch, before its SGD steps: how much of the value targets'
        # variance the value explains, and (continuous) how often a sampled action left the box.
        metrics["value/explained_variance"] = explained_variance(values, targets)
        if not discrete:
            metrics["policy/action_clipped"] = dp.pmean(jnp.mean((jnp.abs(data.action) > 1.0).astype(jnp.float32)))
        return state, (metrics, obs)

    def train_chunk(state: TrainState):
        start_params = state.params  # a local only: the state's layout (the checkpoint) is unchanged
        obs_shape = (config.unroll_length, local_env.num_envs, spec.obs_size)

        def scan_body(carry, _):
            state, _ = carry
            state, (metrics, obs) = iteration(state)
            return (state, obs), metrics

        (state, last_obs), metrics = jax.lax.scan(
            scan_body, (state, jnp.zeros(obs_shape, jnp.float32)), None, length=config.iterations_per_chunk)
        metrics, latest_return = rollout_lib.chunk_metrics(metrics, state.last_episode_return)
        metrics.update(policy_drift(start_params, state.params, last_obs))
        state = state._replace(last_episode_return=latest_return)
        return state, metrics

    def init(key):
        key, net_key, env_key = jax.random.split(key, 3)
        params = net.init(net_key, jnp.zeros((1, spec.obs_size), jnp.float32))
        def dual(value, shape=()):
            return duals_lib.init_dual(value, shape, floor=config.dual_floor,
                                       parametrization=config.dual_parametrization)

        if discrete:
            raw_duals = {"temperature": dual(config.init_temperature), "alpha": dual(config.init_alpha)}
        else:
            shape = (spec.action_size,) if config.per_dim_constraining else ()
            raw_duals = {"temperature": dual(config.init_temperature), "alpha_mean": dual(config.init_alpha, shape),
                         "alpha_std": dual(config.init_alpha_std, shape)}
        return TrainState(
            params=params,
            target_params=params,
            duals=raw_duals,
            opt_state=optimizer.init(params),
            dual_opt_state=dual_optimizer.init(raw_duals),
            popart=PopArtStats(jnp.zeros(()), jnp.ones(()), jnp.zeros((), jnp.int32)),
            env_state=env.reset(env_key),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            sgd_steps=jnp.zeros((), jnp.int32),
            last_episode_return=jnp.zeros((), jnp.float32),
        )

    def evaluate(state: TrainState, key):
        policy_fn = lambda obs: net.apply(state.params, obs, method=VMPONet.policy)
        out = evaluate_policy(eval_env, ops, policy_fn, state.env_state.obs_stats, key)
        if config.sampled_eval:
            # The same resets (same key) with actions sampled from the policy, as the rollouts act:
            # eval/return_mean far below this says the mean is a poor deterministic policy.
            stats = state.env_state.obs_stats
            act_fn = lambda obs, k: to_env_action(sample(policy_fn(normalize(stats, obs)), k))
            sampled = evaluate_episodes(eval_env, act_fn, key)
            out["eval/sampled_return_mean"] = sampled["return_mean"]
            out["eval/sampled_return_std"] = sampled["return_std"]
        return out

    def state_specs(state: TrainState) -> TrainState:
        """The env state split over devices (per env), everything else replicated."""
        return parallel.replicated(state)._replace(env_state=parallel.env_state_specs(state.env_state))

    return Trainer(
        init=dp.jit_init(init, state_specs),
        train_chunk=dp.jit_chunk(train_chunk, state_specs),
        evaluate=jax.jit(evaluate),
        env_steps_per_chunk=config.iterations_per_chunk * batch_size,
        spec=spec,
        state_sharding=dp.state_sharding(state_specs),
        internals={"net": net, "policy_drift": policy_drift, "explained_variance": explained_variance},
    )
