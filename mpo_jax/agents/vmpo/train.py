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
``policy/mean_saturated`` (mean components with ``|mean| >= 0.99`` in box units,
learner minibatches), ``policy/action_clipped`` (sampled action components outside
the box, or with ``action_squash="tanh"`` squashed to within 1% of its edge;
rollouts), ``value/explained_variance`` (``1 - Var(G - V) / Var(G)`` on each
iteration's batch, before its SGD steps), ``policy/kl_chunk`` (KL(pi at the
chunk's start || pi at its end), mean over the chunk's last rollout's states,
summed over action dimensions) and ``policy/mean_shift_chunk`` (the RMS change of
the mean over the same states). ``evaluate`` also reports
``eval/sampled_return_mean`` / ``_std`` (``sampled_eval``): the same resets with
sampled actions, beside the policy mean's ``eval/return_mean``.

Recurrent core (``core="lstm"``, :mod:`mpo_jax.agents.vmpo.recurrent`): the
rollout carries the LSTM state (``TrainState.core_state``, reset at episode starts);
each iteration keeps the state its rollout started from, and the learner reruns the
network over whole env sequences from it: minibatches are ``E / num_minibatches``
envs x ``unroll_length`` steps instead of shuffled single steps.

Multi-task (a :class:`~mpo_jax.envs.MultiTaskVecEnv`, ``--env a,b``): one network
over all tasks, the one-hot task id appended to the (per-task normalised, zero-padded)
observation, padded action dimensions / discrete actions masked (see
:mod:`mpo_jax.envs.multitask`). The value head has one output per task, each sample
reads its task's; with ``popart`` every task has its own statistics
(:class:`~mpo_jax.agents.vmpo.popart.PopArtStats` leaves of shape ``[n]``), the value
loss regresses each task's normalised targets, and the advantages are divided by their
task's std, so that the top-k selection and the temperature compare tasks in the same
units. Metrics gain per-task keys
(``eval/<task>/return_mean``, ``train/<task>/episode_return``, ``popart/<task>/mean``
and ``/std``); ``eval/return_mean`` is the mean over tasks.

``devices=N > 1`` runs ``train_chunk`` as a ``shard_map`` program over ``N``
devices (:mod:`mpo_jax.parallel`): each device steps ``E / N`` envs and computes
their targets and advantages; the iteration's batch is then gathered (once) so
that the global permutation gives every device its ``1 / N`` share of each
minibatch, exactly the samples the single-device run would put there. The
losses' means, sums and the top-k selection run over the global minibatch
(``axis_name``), so the run equals the single-device one to float tolerance.
(Single-task MLP runs only: ``core="lstm"`` and multi-task envs train on one device.)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mpo_jax import duals as duals_lib
from mpo_jax import parallel
from mpo_jax import rollout as rollout_lib
from mpo_jax.agents.base import Trainer
from mpo_jax.agents.policy_ops import evaluate_policy, evaluate_policy_alongside, make_policy_ops, mode_metrics
from mpo_jax.agents.vmpo import recurrent
from mpo_jax.agents.vmpo.config import VMPOConfig
from mpo_jax.agents.vmpo.networks import VMPONet
from mpo_jax.agents.vmpo.popart import PopArtStats, popart_update
from mpo_jax.agents.vmpo.recurrent import CoreState, RecurrentVMPONet
from mpo_jax.envs import MultiTaskVecEnv, VecEnv, evaluate_episodes
from mpo_jax.losses import kl as kl_lib
from mpo_jax.losses import returns as returns_lib
from mpo_jax.losses import vmpo as vmpo_losses
from mpo_jax.losses.constraints import LagrangePenalty
from mpo_jax.running_stats import normalize


def saturated_fraction(mean: jax.Array, edge: float = 0.99) -> jax.Array:
    """Fraction of the components of a policy mean (normalised ``[-1, 1]`` units) with
    ``|mean| >= edge``: at the box's edge, where a tanh mean has almost no gradient left."""
    return jnp.mean((jnp.abs(mean) >= edge).astype(jnp.float32))


class TrainState(NamedTuple):
    params: Any
    target_params: Any  # the old policy pi_old (its value head is unused)
    duals: Any  # raw duals: dict
    opt_state: Any
    dual_opt_state: Any
    popart: PopArtStats
    env_state: Any
    # core="lstm": the recurrent state of every env (recurrent.CoreState) that the next step acts
    # with; None (no leaves: the MLP state's layout and checkpoints are unchanged) for core="mlp".
    core_state: Any
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    sgd_steps: jax.Array
    last_episode_return: jax.Array


def make_trainer(config: VMPOConfig, env: VecEnv, eval_env: VecEnv, devices: int = 1) -> Trainer:
    """Builds the pure functions of a V-MPO run on ``env`` (continuous or discrete actions).

    ``env`` may be a :class:`~mpo_jax.envs.MultiTaskVecEnv` (then ``eval_env`` must be
    one over the same tasks). ``devices``: data-parallel devices (see the module
    docstring); ``num_envs`` and the minibatch size ``num_envs * unroll_length /
    num_minibatches`` must be multiples of it.
    """
    spec = env.spec
    multi = isinstance(env, MultiTaskVecEnv)
    lstm = config.core == "lstm"
    config.validate_for_env(env.num_envs)
    num_envs = env.num_envs
    if (multi or lstm) and devices != 1:
        what = "core='lstm'" if lstm else f"a multi-task env ({spec.name})"
        raise ValueError(f"devices={devices} is invalid with {what}; allowed: devices=1")
    if multi != isinstance(eval_env, MultiTaskVecEnv) or (multi and eval_env.task_names != env.task_names):
        raise ValueError(f"make_trainer: eval_env ({eval_env.spec.name}) must have the tasks of env ({spec.name})")
    if lstm and num_envs % config.num_minibatches:
        raise ValueError(
            f"num_minibatches={config.num_minibatches} is invalid with core='lstm' and num_envs={num_envs} "
            f"(a minibatch is whole env sequences); allowed: a divisor of {num_envs}")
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
    num_tasks = env.num_tasks if multi else 1
    task_labels = env.task_labels if multi else ()
    obs_size = env.agent_obs_size if multi else spec.obs_size
    task_ids = jnp.asarray(env.task_ids) if multi else None  # [E], block layout
    action_mask = jnp.asarray(env.action_mask) if multi else None  # [n, A] or [n, K]
    generic = multi or lstm  # the rollout / learner paths below; the single-task MLP keeps its own

    if lstm:
        net = RecurrentVMPONet(
            discrete, num_outputs, config.policy_hidden_sizes, config.lstm_size, config.activation,
            config.init_std, config.min_std, config.tanh_mean, num_tasks,
        )
    else:
        net = VMPONet(
            discrete, num_outputs, config.policy_hidden_sizes, config.value_hidden_sizes,
            config.shared_torso, config.activation, config.init_std, config.min_std, config.tanh_mean, num_tasks,
        )
    optimizer = optax.chain(optax.clip_by_global_norm(config.grad_norm_clip), optax.adam(config.learning_rate))
    dual_optimizer = duals_lib.make_dual_optimizer(config.dual_learning_rate, config.dual_parametrization)
    ops = make_policy_ops(spec, config.action_squash)
    to_env_action, log_prob, sample = ops.to_env_action, ops.log_prob, ops.sample
    def at_box_edge(action):
        """policy/action_clipped: sampled components the clip changed (tanh: squashed to within 1% of
        the edge, where tanh's gradient is below 0.02)."""
        if config.action_squash == "tanh":
            return (jnp.abs(jnp.tanh(action)) >= 0.99).astype(jnp.float32)
        return (jnp.abs(action) > 1.0).astype(jnp.float32)

    def project(raw):
        return duals_lib.project(raw, config.dual_floor, config.dual_parametrization)

    # ---- multi-task plumbing (identities for one task) ---------------------------------------------

    def env_ids(batch_shape):
        """Task ids of the env axis (the last of ``batch_shape``) broadcast to ``batch_shape``."""
        return jnp.broadcast_to(task_ids, batch_shape) if multi else None

    def mask_policy(out, ids):
        """Policy outputs with each sample's unused action dimensions fixed (mean 0, std
        init_std: constants, no gradient, no KL) or its task's missing discrete actions at
        logit -1e9 (probability 0). ``ids``: the samples' task ids (batch shape)."""
        if not multi:
            return out
        valid = action_mask[ids]
        if discrete:
            return jnp.where(valid, out, -1e9)
        mean, std = out
        return jnp.where(valid, mean, 0.0), jnp.where(valid, std, config.init_std)

    def valid_mean(x, ids):
        """Mean of ``x [..., A]`` over the action dimensions the samples' tasks use."""
        if not multi:
            return jnp.mean(x)
        w = jnp.broadcast_to(action_mask[ids], x.shape).astype(jnp.float32)
        return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)

    def select_task(value, ids):
        """Each sample's own task output of a multi-task value ``[..., n]``."""
        if not multi:
            return value
        ids = jnp.broadcast_to(ids, value.shape[:-1])
        return jnp.take_along_axis(value, ids[..., None], axis=-1)[..., 0]

    def popart_stats(popart, ids):
        if not multi:
            return popart.mean, popart.std
        return popart.mean[ids], popart.std[ids]

    def obs_fn(env_state, raw):
        """Raw observations ``[..., E, O]`` -> the network's input (normalised; multi-task:
        per task, padded, with the one-hot task id)."""
        return env.normalize(env_state, raw) if multi else normalize(env_state.obs_stats, raw)

    def current_obs(env_state):
        return env.raw_obs(env_state) if multi else env_state.obs

    def action_input(action, ids):
        """The previous-action input of the LSTM (unused action dims zeroed)."""
        x = recurrent.encode_action(action, discrete, num_outputs)
        if multi and not discrete:
            x = jnp.where(action_mask[ids], x, 0.0)
        return x

    def explained_variance(values, targets):
        """``1 - Var(G - V) / Var(G)`` over the (global) batch: 1 for a perfect value, 0 for one no
        better than the targets' mean, negative for a worse one. Affine-invariant, so PopArt's
        normalisation does not change it."""
        moments = lambda x: dp.pmean(jnp.stack([jnp.mean(x), jnp.mean(jnp.square(x))]))
        t1, t2 = moments(targets)
        e1, e2 = moments(targets - values)
        return 1.0 - (e2 - jnp.square(e1)) / jnp.maximum(t2 - jnp.square(t1), 1e-8)

    def drift_metrics(old, new, ids=None):
        if discrete:
            return {"policy/kl_chunk": dp.pmean(jnp.mean(kl_lib.categorical_kl(old, new)))}
        (old_mean, old_std), (new_mean, new_std) = old, new
        return {
            "policy/kl_chunk": dp.pmean(jnp.mean(kl_lib.gaussian_kl(old_mean, old_std, new_mean, new_std))),
            "policy/mean_shift_chunk": jnp.sqrt(dp.pmean(valid_mean(jnp.square(new_mean - old_mean), ids))),
        }

    def policy_drift(old_params, new_params, obs):
        """How far the policy moved between two parameter sets, on normalised observations ``obs``
        ``[..., O]`` (this device's): ``policy/kl_chunk`` = mean over states of KL(pi_old || pi_new)
        (summed over action dims), and for Gaussians ``policy/mean_shift_chunk`` = the RMS change of
        the mean (the deterministic action, normalised units)."""
        flat = obs.reshape((-1, obs.shape[-1]))
        old = net.apply(old_params, flat, method=VMPONet.policy)
        new = net.apply(new_params, flat, method=VMPONet.policy)
        return drift_metrics(old, new)

    def denormalised_value(params, popart, obs):
        v = net.apply(params, obs, method=VMPONet.value)
        return v * popart.std + popart.mean if config.popart else v

    def denormalise(v, popart, ids):
        if not config.popart:
            return v
        mean, std = popart_stats(popart, ids)
        return v * std + mean

    def rollout(state: TrainState, key):
        def act_fn(env_state, step_key):
            policy_out = net.apply(state.target_params, normalize(env_state.obs_stats, env_state.obs),
                                   method=VMPONet.policy)
            action = dp.sample_global(lambda k, out: sample(out, k), step_key, policy_out)
            return action, to_env_action(action), ()

        return rollout_lib.unroll(local_env, act_fn, state.env_state, key, config.unroll_length)

    def rollout_generic(state: TrainState, key):
        """``unroll_length`` steps with the old policy (multi-task and / or recurrent):
        ``(env_state, core_state, Unroll, (return_sum [E], episodes [E], diverged [E]))``; ``Unroll.aux``
        holds the policy outputs the actions were drawn from."""
        ids = env_ids((num_envs,))

        def one_step(carry, step_key):
            env_state, core = carry
            obs = obs_fn(env_state, current_obs(env_state))
            if lstm:
                policy_out, _, lstm_carry = net.apply(state.target_params, core, obs)
            else:
                policy_out = net.apply(state.target_params, obs, method=VMPONet.policy)
            policy_out = mask_policy(policy_out, ids)
            action = sample(policy_out, step_key)
            env_state, tr = env.step(env_state, to_env_action(action))
            if lstm:
                core = recurrent.advance(lstm_carry, action_input(action, ids), tr.reward, tr.done)
            row = rollout_lib.Unroll(tr.obs, action, tr.reward, tr.discount, tr.done, tr.next_obs, policy_out)
            return (env_state, core), (row, tr.episode_return * tr.done, tr.done, tr.diverged)

        (env_state, core), (rows, returns, dones, diverged) = jax.lax.scan(
            one_step, (state.env_state, state.core_state), jax.random.split(key, config.unroll_length))
        return env_state, core, rows, (jnp.sum(returns, axis=0), jnp.sum(dones, axis=0), jnp.sum(diverged, axis=0))

    def sequence_outputs(params, core0, obs, a_in, reward, done, ids):
        """Recurrent policy outputs (masked) and values over a segment ``[T, E']``."""
        out = recurrent.learner_unroll(net, params, core0, obs, a_in, reward, done)
        return mask_policy(out.policy, ids), out.value, out.carry

    def forward(params, target_params, mb):
        """Online policy and value, old policy, and the minibatch's samples, flattened to
        ``[B, ...]``: ``(policy_out, value, old_out, action, targets, adv, ids)``."""
        if lstm:
            core0, obs, a_in, action, reward, done, targets, adv, ids_e = mb
            # The minibatch's own envs' tasks (the envs were permuted): [T, E / M].
            ids = jnp.broadcast_to(ids_e, done.shape) if multi else None
            policy_out, value, _ = sequence_outputs(params, core0, obs, a_in, reward, done, ids)
            old_out, _, _ = sequence_outputs(target_params, core0, obs, a_in, reward, done, ids)
            flat = lambda x: x.reshape((-1,) + x.shape[2:])
            policy_out, value, old_out, action, targets, adv = jax.tree.map(
                flat, (policy_out, value, old_out, action, targets, adv))
            ids = None if ids is None else flat(ids)
            return policy_out, select_task(value, ids), jax.lax.stop_gradient(old_out), action, targets, adv, ids
        obs, action, targets, adv, ids = mb
        policy_out, value = net.apply(params, obs)
        old_out = net.apply(target_params, obs, method=VMPONet.policy)
        policy_out, old_out = mask_policy(policy_out, ids), mask_policy(old_out, ids)
        return policy_out, select_task(value, ids), jax.lax.stop_gradient(old_out), action, targets, adv, ids

    def losses(params, raw_duals, target_params, popart, mb):
        if generic:
            policy_out, value, old_out, action, targets, adv, ids = forward(params, target_params, mb)
        else:
            obs, action, targets, adv = mb
            policy_out, value = net.apply(params, obs)
            old_out = jax.lax.stop_gradient(net.apply(target_params, obs, method=VMPONet.policy))
            ids = None
        if config.popart:
            pop_mean, pop_std = popart_stats(popart, ids)
            norm_targets = (targets - pop_mean) / pop_std
        else:
            norm_targets = targets
        # The named scopes label the step's parts in a profiler trace (benchmarks/profile.py).
        with jax.named_scope("value"):
            value_loss, _ = vmpo_losses.value_loss(value, norm_targets, axis_name=axis)

        with jax.named_scope("e_step"):
            temperature = project(raw_duals["temperature"])
            temp_loss, e = vmpo_losses.temperature_loss(
                adv, temperature, config.epsilon_eta, config.top_fraction, axis_name=axis
            )
        with jax.named_scope("m_step"):
            policy_loss, _ = vmpo_losses.weighted_log_likelihood_loss(
                e.weights, log_prob(policy_out, action), axis_name=axis
            )
        metrics = {}
        if discrete:
            kl_loss, k = vmpo_losses.categorical_kl_constraint(
                policy_out, old_out, LagrangePenalty(project(raw_duals["alpha"]), config.epsilon_alpha),
                axis_name=axis,
            )
            metrics.update({"kl/policy": k.kl, "dual/alpha": k.alpha, "loss/alpha": k.loss_alpha})
        else:
            (old_mean, old_std), (mean, std) = old_out, policy_out
            per_dim = config.per_dim_constraining
            kl_loss, k = vmpo_losses.gaussian_kl_constraint(
                mean, std, old_mean, old_std,
                LagrangePenalty(project(raw_duals["alpha_mean"]), config.epsilon_alpha_mean, per_dim),
                LagrangePenalty(project(raw_duals["alpha_std"]), config.epsilon_alpha_std, per_dim),
                axis_name=axis,
            )
            metrics.update({
                "kl/mean": k.mean.kl, "kl/std": k.std.kl, "dual/alpha_mean": k.mean.alpha,
                "dual/alpha_std": k.std.alpha, "policy/std_mean": dp.pmean(valid_mean(std, ids)),
                # Mean components at the box's edge, in box units (ops.to_box: a clip leaves |mean| >= 0.99
                # as it is): a tanh mean or a tanh squash has almost no gradient left there.
                "policy/mean_saturated": dp.pmean(
                    saturated_fraction(ops.to_box(mean)) if ids is None
                    else valid_mean((jnp.abs(ops.to_box(mean)) >= 0.99) * 1.0, ids)),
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
        with jax.named_scope("optimizer"):
            # Each device's gradient of the global loss -> the global gradient (mpo_jax.parallel).
            grads, dual_grads = dp.pmean((grads, dual_grads))
            updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
            d_updates, dual_opt_state = dual_optimizer.update(dual_grads, state.dual_opt_state, state.duals)
            duals = optax.apply_updates(state.duals, d_updates)
        sgd_steps = state.sgd_steps + 1
        with jax.named_scope("target_update"):
            refresh = (sgd_steps % config.target_update_period) == 0
            target_params = jax.tree.map(lambda t, o: jnp.where(refresh, o, t), state.target_params, params)
        metrics["grad/norm"] = optax.tree.norm(grads)
        return state._replace(params=params, duals=duals, opt_state=opt_state, dual_opt_state=dual_opt_state,
                              target_params=target_params, sgd_steps=sgd_steps), metrics

    def iteration(state: TrainState):
        """One rollout and its SGD steps: ``state -> (state, (metrics, obs))``, ``obs`` the rollout's
        normalised observations ``[T, E / N, O]`` (this device's envs)."""
        key, rollout_key, perm_key = jax.random.split(state.key, 3)
        with jax.named_scope("rollout"):
            env_state, data, episodes = rollout(state, rollout_key)
        obs_stats = env_state.obs_stats
        obs = normalize(obs_stats, data.obs)
        next_obs = normalize(obs_stats, data.next_obs)
        # V(s_t) and V(s_t+1) in one network call: [2, T, E].
        values, v_tp1 = denormalised_value(state.params, state.popart, jnp.stack([obs, next_obs]))
        targets = returns_lib.n_step_targets(
            data.reward * config.reward_scale, data.discount, data.done, v_tp1, config.discount, n_step
        )
        adv = returns_lib.advantages(targets, values)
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
            metrics["policy/action_clipped"] = dp.pmean(jnp.mean(at_box_edge(data.action)))
        return state, (metrics, obs)

    def drift_generic(old_params, new_params, segment):
        """:func:`policy_drift` over the states of the last rollout segment (multi-task: masked;
        recurrent: the network rerun over the segment from its initial core state)."""
        ids = env_ids((config.unroll_length, num_envs))
        if lstm:
            core0, obs, a_in, reward, done = segment
            old = sequence_outputs(old_params, core0, obs, a_in, reward, done, ids)[0]
            new = sequence_outputs(new_params, core0, obs, a_in, reward, done, ids)[0]
        else:
            old = mask_policy(net.apply(old_params, segment, method=VMPONet.policy), ids)
            new = mask_policy(net.apply(new_params, segment, method=VMPONet.policy), ids)
        width = old.shape[-1] if discrete else old[0].shape[-1]
        flat = lambda x: x.reshape((-1, width))
        return drift_metrics(jax.tree.map(flat, old), jax.tree.map(flat, new),
                             None if ids is None else ids.reshape(-1))

    def iteration_generic(state: TrainState):
        """:func:`iteration` for multi-task and / or recurrent runs: ``state -> (state, (metrics,
        segment))``, ``segment`` what :func:`drift_generic` needs of the rollout."""
        key, rollout_key, perm_key = jax.random.split(state.key, 3)
        core0 = state.core_state  # the state the segment starts from: the learner reruns from it
        with jax.named_scope("rollout"):
            env_state, core, data, (return_sum, episodes, diverged) = rollout_generic(state, rollout_key)
        obs = obs_fn(env_state, data.obs)
        next_obs = obs_fn(env_state, data.next_obs)
        ids = env_ids(data.done.shape)  # [T, E]
        if lstm:
            a_in = action_input(data.action, ids)
            out = recurrent.learner_unroll(net, state.params, core0, obs, a_in, data.reward, data.done)
            v = out.value
            v_next = recurrent.bootstrap_values(net, state.params, out.carry, next_obs, a_in, data.reward)
        else:
            v, v_next = net.apply(state.params, jnp.stack([obs, next_obs]), method=VMPONet.value)
        values = denormalise(select_task(v, ids), state.popart, ids)
        v_tp1 = denormalise(select_task(v_next, ids), state.popart, ids)
        targets = returns_lib.n_step_targets(
            data.reward * config.reward_scale, data.discount, data.done, v_tp1, config.discount, n_step
        )
        adv = returns_lib.advantages(targets, values)
        params, popart = state.params, state.popart
        if config.popart:
            params, popart = popart_update(params, popart, targets, config.popart_step_size, task_ids=ids)
            if multi:  # each task's advantages in units of its own return scale
                adv = adv / popart_stats(popart, ids)[1]
        state = state._replace(
            key=key, env_state=env_state, core_state=core, params=params, popart=popart,
            env_steps=state.env_steps + batch_size, iteration=state.iteration + 1,
        )
        if lstm:
            # Whole env sequences: permute envs, E / M of them (all T steps) per minibatch.
            per_env = (core0, task_ids if multi else jnp.zeros((num_envs,), jnp.int32))
            per_step = (obs, a_in, data.action, data.reward, data.done, targets, adv)
            envs_per_mb = num_envs // config.num_minibatches

            def minibatches(perm):
                steps = jax.tree.map(
                    lambda x: jnp.moveaxis(x[:, perm].reshape(
                        (x.shape[0], config.num_minibatches, envs_per_mb) + x.shape[2:]), 1, 0), per_step)
                envs = jax.tree.map(
                    lambda x: x[perm].reshape((config.num_minibatches, envs_per_mb) + x.shape[1:]), per_env)
                (c0, ids_e), (o, ai, a, r, d, g, A) = envs, steps
                return (c0, o, ai, a, r, d, g, A, ids_e)

            num_items = num_envs
            segment = (core0, obs, a_in, data.reward, data.done)
        else:
            flat = lambda x: x.reshape((batch_size,) + x.shape[2:])
            batch = jax.tree.map(flat, (obs, data.action, targets, adv, ids))

            def minibatches(perm):
                return jax.tree.map(
                    lambda x: x[perm].reshape((config.num_minibatches, minibatch_size) + x.shape[1:]), batch)

            num_items = batch_size
            segment = obs

        def epoch(state, k):
            return jax.lax.scan(sgd_step, state, minibatches(jax.random.permutation(k, num_items)))

        state, metrics = jax.lax.scan(epoch, state, jax.random.split(perm_key, config.num_epochs))
        metrics = jax.tree.map(jnp.mean, metrics)
        if multi:
            metrics["_task_return_sum"] = jnp.sum(return_sum.reshape(num_tasks, -1), axis=1)
            metrics["_task_episodes"] = jnp.sum(episodes.reshape(num_tasks, -1), axis=1)
            metrics[rollout_lib.DIVERGED] = jnp.sum(diverged)
            if config.popart:
                for i, label in enumerate(task_labels):
                    metrics[f"popart/{label}/mean"] = popart.mean[i]
                    metrics[f"popart/{label}/std"] = popart.std[i]
        else:
            metrics.update(rollout_lib.iteration_episode_metrics(
                rollout_lib.EpisodeStats(jnp.sum(return_sum), jnp.sum(episodes), jnp.sum(diverged))))
        metrics["value/explained_variance"] = explained_variance(values, targets)
        if not discrete:
            metrics["policy/action_clipped"] = valid_mean(at_box_edge(data.action), ids)
        return state, (metrics, segment)

    def task_chunk_metrics(metrics, previous):
        """Chunk reduction of a multi-task run: per-task episode returns (``previous`` [n] where a
        task finished no episode in the chunk); ``train/episode_return`` is their mean."""
        metrics = dict(metrics)
        sums, counts = jnp.sum(metrics.pop("_task_return_sum"), 0), jnp.sum(metrics.pop("_task_episodes"), 0)
        diverged = jnp.sum(metrics.pop(rollout_lib.DIVERGED))
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics[rollout_lib.DIVERGED] = diverged
        latest = jnp.where(counts > 0, sums / jnp.maximum(counts, 1.0), previous)
        metrics["train/episode_return"] = jnp.mean(latest)
        metrics["train/episodes"] = jnp.sum(counts)
        for i, label in enumerate(task_labels):
            metrics[f"train/{label}/episode_return"] = latest[i]
            metrics[f"train/{label}/episodes"] = counts[i]
        return metrics, latest

    def train_chunk(state: TrainState):
        start_params = state.params  # a local only: the state's layout (the checkpoint) is unchanged
        step = iteration_generic if generic else iteration
        if generic:
            last_segment = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(step, state)[1][1])
        else:
            last_segment = jnp.zeros((config.unroll_length, local_env.num_envs, spec.obs_size), jnp.float32)

        def scan_body(carry, _):
            state, _ = carry
            state, (metrics, segment) = step(state)
            return (state, segment), metrics

        (state, last_segment), metrics = jax.lax.scan(
            scan_body, (state, last_segment), None, length=config.iterations_per_chunk)
        if multi:
            metrics, latest_return = task_chunk_metrics(metrics, state.last_episode_return)
        else:
            metrics, latest_return = rollout_lib.chunk_metrics(metrics, state.last_episode_return)
        drift = drift_generic if generic else policy_drift
        metrics.update(drift(start_params, state.params, last_segment))
        state = state._replace(last_episode_return=latest_return)
        return state, metrics

    def init(key):
        key, net_key, env_key = jax.random.split(key, 3)
        if lstm:
            params = net.init(net_key, recurrent.zero_core(1, config.lstm_size, num_outputs),
                              jnp.zeros((1, obs_size), jnp.float32))
        else:
            params = net.init(net_key, jnp.zeros((1, obs_size), jnp.float32))
        def dual(value, shape=()):
            return duals_lib.init_dual(value, shape, floor=config.dual_floor,
                                       parametrization=config.dual_parametrization)

        if discrete:
            raw_duals = {"temperature": dual(config.init_temperature), "alpha": dual(config.init_alpha)}
        else:
            shape = (spec.action_size,) if config.per_dim_constraining else ()
            raw_duals = {"temperature": dual(config.init_temperature), "alpha_mean": dual(config.init_alpha, shape),
                         "alpha_std": dual(config.init_alpha_std, shape)}
        stats_shape = (num_tasks,) if multi else ()
        return TrainState(
            params=params,
            target_params=params,
            duals=raw_duals,
            opt_state=optimizer.init(params),
            dual_opt_state=dual_optimizer.init(raw_duals),
            popart=PopArtStats(jnp.zeros(stats_shape), jnp.ones(stats_shape), jnp.zeros((), jnp.int32)),
            env_state=env.reset(env_key),
            core_state=recurrent.zero_core(num_envs, config.lstm_size, num_outputs) if lstm else None,
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            sgd_steps=jnp.zeros((), jnp.int32),
            last_episode_return=jnp.zeros(stats_shape, jnp.float32),
        )

    def evaluate_single_mlp(state: TrainState, key):
        policy_fn = lambda obs: net.apply(state.params, obs, method=VMPONet.policy)
        stats = state.env_state.obs_stats
        if not config.sampled_eval:
            return evaluate_policy(eval_env, ops, policy_fn, stats, key)
        # A copy of every episode (same resets, same loop) acts with actions sampled from the
        # policy, as the rollouts do: eval/return_mean far below this says the mean is a poor
        # deterministic policy.
        out, [sampled] = evaluate_policy_alongside(eval_env, ops, policy_fn, stats, key,
                                                   [lambda _obs, policy_out, k: sample(policy_out, k)])
        out["eval/sampled_return_mean"] = sampled["return_mean"]
        out["eval/sampled_return_std"] = sampled["return_std"]
        return out

    def evaluate_task(state: TrainState, key, task: int | None):
        """Episodes of one task (``None``: the single task) with the mean action and, with
        ``sampled_eval``, a second copy of each (same resets, the same loop) with sampled
        actions; a recurrent policy carries its own core state, zeros at each env's first
        step. Returns evaluate_episodes' results with a leading axis: the mean's, then the
        samples' (``[1]`` or ``[2]``)."""
        task_env = eval_env.envs[task] if multi else eval_env
        n = task_env.num_envs
        copies = 2 if config.sampled_eval else 1
        ids = jnp.full((copies * n,), task, jnp.int32) if multi else None

        def agent_obs(raw):
            if multi:
                return eval_env.task_obs(task, state.env_state.tasks[task].obs_stats, raw)
            return normalize(state.env_state.obs_stats, raw)

        def env_action(action):
            action = to_env_action(action)
            return eval_env.task_action(task, action) if multi else action

        def choose(policy_out, k):
            """The mean action in the first ``n`` rows, a sample in the next ``n``."""
            mean = ops.mode(jax.tree.map(lambda x: x[:n], policy_out))
            if copies == 1:
                return mean
            return jnp.concatenate([mean, sample(jax.tree.map(lambda x: x[n:], policy_out), k)], axis=0)

        if lstm:
            def act(core, raw, k):
                policy_out, _, lstm_carry = net.apply(state.params, core, agent_obs(raw))
                action = choose(mask_policy(policy_out, ids), k)
                return env_action(action), lstm_carry, action_input(action, ids)

            return recurrent.evaluate_recurrent(
                task_env, act, recurrent.zero_core(copies * n, config.lstm_size, num_outputs), key, copies=copies)

        def act_fn(raw, k):
            policy_out = mask_policy(net.apply(state.params, agent_obs(raw), method=VMPONet.policy), ids)
            return env_action(choose(policy_out, k))

        return evaluate_episodes(task_env, act_fn, key, copies=copies)

    def evaluate(state: TrainState, key):
        if not generic:
            return evaluate_single_mlp(state, key)
        tasks = list(range(num_tasks)) if multi else [None]
        keys = jax.random.split(key, num_tasks) if multi else [key]
        out, returns, lengths, sampled_means = {}, [], [], []
        for task, k in zip(tasks, keys):
            both = evaluate_task(state, k, task)
            res = {name: value[0] for name, value in both.items()}
            returns.append(res["returns"])
            lengths.append(res["lengths"])
            prefix = f"eval/{task_labels[task]}/" if multi else "eval/"
            out.update({prefix + name.removeprefix("eval/"): value for name, value in mode_metrics(res).items()})
            if config.sampled_eval:
                out[prefix + "sampled_return_mean"] = both["return_mean"][1]
                out[prefix + "sampled_return_std"] = both["return_std"][1]
                sampled_means.append(both["return_mean"][1])
        if multi:
            # Overall: the mean over tasks of each task's mean return; the band over all episodes.
            every = jnp.concatenate(returns)
            out.update({
                "eval/return_mean": jnp.mean(jnp.stack([out[f"eval/{t}/return_mean"] for t in task_labels])),
                "eval/return_std": jnp.std(every), "eval/return_min": jnp.min(every),
                "eval/return_max": jnp.max(every),
                "eval/length_mean": jnp.mean(jnp.concatenate(lengths).astype(jnp.float32)),
            })
            if config.sampled_eval:
                out["eval/sampled_return_mean"] = jnp.mean(jnp.stack(sampled_means))
        return out

    def state_specs(state: TrainState) -> TrainState:
        """The env state split over devices (per env), everything else replicated."""
        return parallel.replicated(state)._replace(env_state=parallel.env_state_specs(state.env_state))

    internals = {"net": net, "policy_drift": drift_generic if generic else policy_drift,
                 "explained_variance": explained_variance, "losses": losses, "mask_policy": mask_policy,
                 "obs_fn": obs_fn, "iteration": iteration_generic if generic else iteration}
    if generic:
        internals.update(rollout=rollout_generic, sequence_outputs=sequence_outputs, action_input=action_input)
    return Trainer(
        init=dp.jit_init(init, state_specs),
        train_chunk=dp.jit_chunk(train_chunk, state_specs),
        evaluate=jax.jit(evaluate),
        env_steps_per_chunk=config.iterations_per_chunk * batch_size,
        spec=spec,
        state_sharding=dp.state_sharding(state_specs),
        internals=internals,
    )
