"""MPO trainer: rollout, replay, Retrace critic, E-step and decoupled M-step in one program.

The whole training step lives in :func:`make_trainer`; read it top to bottom:

* ``act``          - sample actions from the online policy (behaviour policy mu)
* ``rollout``      - ``unroll_length`` vmapped env steps, recorded for replay
* ``losses``       - one SGD step's objective:
    critic   : Retrace targets from the target networks (Munos et al. 2016), or with
               ``critic_targets="n_step"`` uncorrected n-step returns (Acme's default); with
               ``num_critics=2`` from the minimum of the two target critics; with
               ``critic_type="categorical"`` projected distributional targets (C51), one-step
               or n-step
    E-step   : non-parametric q from N target-policy samples, temperature dual
               (MPO paper eq. 7-8, :func:`mpo_jax.losses.mpo.temperature_loss`); with
               ``action_penalization`` a second one on the out-of-box cost
    M-step   : weighted maximum likelihood with decoupled KL constraints on mean
               and std (:func:`mpo_jax.losses.mpo.decoupled_gaussian_m_step`)
    (``e_step="parametric"``: instead of both, reparameterised gradients of E_pi[Q'] under
               the same decoupled bounds, :func:`mpo_jax.losses.mpo.parametric_e_step`)
* ``sgd_step``     - gradients, three optax optimisers (policy, critic, duals),
                     target update
* ``iteration``    - rollout -> replay insert -> ``sgd_steps_per_iteration`` SGD steps
* ``train_chunk``  - ``lax.scan`` over ``iterations_per_chunk`` iterations, jitted

Design choices worth knowing:

* The E-step and M-step use the *bootstrap* states ``x'_t`` of the sampled
  sequences (the observation each step reached, before auto-reset). The critic's
  Retrace targets need ``E_pi Q(x'_t, .)`` from N target-policy samples at exactly
  those states, so the same ``[N, L, B]`` Q-values serve the E-step and the
  targets: one batched critic call instead of two. Terminal ``x'_t`` (discount 0)
  are masked out of the E- and M-step means: no Retrace target ever lands on a
  terminal state, so the critic's values there are untrained extrapolation.
* Actions are normalised to ``[-1, 1]``. Replay stores the raw Gaussian sample u so
  that ``pi(u)/mu(u)`` is a ratio of densities; the env and the critic see
  ``to_box(u)``: u clipped to the box, or ``tanh(u)`` with ``action_squash="tanh"``
  (a squashed Gaussian, as in SAC: the Jacobian cancels in the ratio and in the
  weighted likelihood's gradient, and the KLs are those of the Gaussians in u).
* Observations are stored raw and normalised with the env's current running
  statistics at use time.
* ``devices=N > 1`` runs ``train_chunk`` as a ``shard_map`` program over ``N``
  devices (:mod:`mpo_jax.parallel`): each device steps ``E / N`` envs and holds
  their replay columns; every SGD step samples the *global* ``B`` sequences as
  the single-device run does, each device computing the losses of ``B / N`` of
  them (:func:`mpo_jax.replay.sample_sequences_sharded`). Losses, metrics and
  hence gradients are global means, so the run equals the single-device one to
  float tolerance.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import PartitionSpec as P

from mpo_jax import duals as duals_lib
from mpo_jax import parallel
from mpo_jax import replay as replay_lib
from mpo_jax import rollout as rollout_lib
from mpo_jax.agents.base import Trainer
from mpo_jax.agents.policy_ops import evaluate_policy, evaluate_policy_alongside, make_policy_ops
from mpo_jax.agents.mpo.config import MPOConfig
from mpo_jax.distributions import gaussian_log_prob, gaussian_sample
from mpo_jax.envs import VecEnv
from mpo_jax.losses import mpo as mpo_losses
from mpo_jax.losses.constraints import LagrangePenalty
from mpo_jax.losses import returns as returns_lib
from mpo_jax.losses import categorical
from mpo_jax.networks import CategoricalQCritic, GaussianPolicy, QCritic, QEnsemble
from mpo_jax.running_stats import normalize


# With action_squash="tanh" the uniform prefill keeps its actions inside (-1, 1) by this much, so
# that atanh stays finite: |u| <= atanh(0.999) = 3.8.
UNIFORM_EDGE = 0.999


class Params(NamedTuple):
    policy: Any
    critic: Any


class DualParams(NamedTuple):
    """Raw (unprojected) dual variables; ``duals.project`` gives their values."""

    temperature: jax.Array  # []
    alpha_mean: jax.Array  # [D] per-dimension, else []
    alpha_std: jax.Array  # [D] per-dimension, else []
    # [] with action_penalization, else None (no leaf: runs without it keep their state layout).
    temperature_penalty: jax.Array | None = None


class OptStates(NamedTuple):
    policy: Any
    critic: Any
    duals: Any


class ReplayRow(NamedTuple):
    """What one env step stores: ``[E, ...]`` per row, ``[C, E, ...]`` in replay."""

    obs: jax.Array
    action: jax.Array  # raw Gaussian sample, normalised units
    behaviour_log_prob: jax.Array
    reward: jax.Array
    discount: jax.Array
    done: jax.Array
    next_obs: jax.Array


class TrainState(NamedTuple):
    params: Params
    target_params: Params
    duals: DualParams
    opt_states: OptStates
    replay: replay_lib.ReplayState
    env_state: Any
    key: jax.Array
    env_steps: jax.Array  # int32, agent steps summed over envs
    iteration: jax.Array  # int32
    sgd_steps: jax.Array  # int32
    last_episode_return: jax.Array  # float32, mean return of the latest finished episodes


def make_trainer(config: MPOConfig, env: VecEnv, eval_env: VecEnv, devices: int = 1) -> Trainer:
    """Builds the pure functions of an MPO run on ``env``.

    Args:
      config: validated :class:`MPOConfig`.
      env: training env batch (``env.num_envs`` parallel envs).
      eval_env: separate env batch for evaluation episodes.
      devices: data-parallel devices (see the module docstring); ``num_envs`` and
        ``batch_sequences`` must be multiples of it.

    Returns:
      a :class:`mpo_jax.agents.base.Trainer`.
    """
    spec = env.spec
    if spec.discrete:
        raise ValueError(f"MPO here supports continuous actions only; {spec.name} is discrete")
    config.validate_for_env(env.num_envs)
    num_envs = env.num_envs
    dp = parallel.DataParallel(devices)
    dp.check_split(config.batch_sequences, "batch_sequences")
    local_env = dp.local_env(env)  # what one device steps inside train_chunk
    action_size = spec.action_size
    replay_rows = config.replay_rows(num_envs)
    prefill_steps = config.prefill_steps(num_envs)
    num_samples = config.num_samples

    ops = make_policy_ops(spec)  # its to_env_action and mode take actions already in the box
    squash = config.action_squash == "tanh"
    parametric = config.e_step == "parametric"
    # A Gaussian sample (normalised units) -> the action in [-1, 1] the env and the critic see.
    to_box = make_policy_ops(spec, config.action_squash).to_box
    to_env_action = lambda u: ops.to_env_action(to_box(u))

    policy_net = GaussianPolicy(
        action_size, config.policy_hidden_sizes, config.activation, config.init_std, config.min_std,
        config.tanh_mean, config.policy_layer_norm,
    )
    distributional = config.critic_type == "categorical"
    support = categorical.atoms(config.v_min, config.v_max, config.num_atoms) if distributional else None
    if distributional:
        # The atom nearest a return of 0, from the config's floats (numpy: make_trainer may run under a trace).
        zero_atom = int(np.argmin(np.abs(np.linspace(config.v_min, config.v_max, config.num_atoms))))
        critic_net = CategoricalQCritic(config.num_atoms, config.critic_hidden_sizes, config.activation,
                                        config.critic_layer_norm,
                                        zero_atom if config.categorical_init_at_zero else None)
    elif config.num_critics == 1:  # the parameter tree of runs saved before num_critics existed
        critic_net = QCritic(config.critic_hidden_sizes, config.activation, config.critic_layer_norm)
    else:
        critic_net = QEnsemble(config.num_critics, config.critic_hidden_sizes, config.activation,
                               config.critic_layer_norm)

    def clip_grads_adam(lr):
        opt = optax.chain(optax.clip_by_global_norm(config.grad_norm_clip), optax.adam(lr))
        return optax.flatten(opt) if config.flat_optimizer else opt

    policy_opt = clip_grads_adam(config.policy_learning_rate)
    critic_opt = clip_grads_adam(config.critic_learning_rate)
    dual_opt = duals_lib.make_dual_optimizer(config.dual_learning_rate, config.dual_parametrization)

    def project(raw):
        return duals_lib.project(raw, config.dual_floor, config.dual_parametrization)

    def policy_apply(params, obs):
        return policy_net.apply(params, obs)

    def critic_logits(params, obs, action):
        """``[..., num_atoms]`` logits of the categorical critic at the actions ``to_box(action)``."""
        return critic_net.apply(params, obs, to_box(action))

    def critics_apply(params, obs, action):
        """``[K, ...]`` values of the ``num_critics`` critics (a categorical one's mean) at the
        actions ``to_box(action)``."""
        if distributional:
            return categorical.categorical_mean(critic_logits(params, obs, action), support)[None]
        q = critic_net.apply(params, obs, to_box(action))
        return q[None] if config.num_critics == 1 else q

    def critic_apply(params, obs, action):
        """The critics' pessimistic value: the minimum over the ensemble (the critic itself for K=1)."""
        return jnp.min(critics_apply(params, obs, action), axis=0)

    def act(policy_params, obs_stats, obs, key):
        mean, std = policy_apply(policy_params, normalize(obs_stats, obs))
        action = dp.sample_global(gaussian_sample, key, mean, std)
        return action, gaussian_log_prob(action, mean, std)

    def rollout(policy_params, env_state, key, num_steps: int, uniform: bool = False, venv=local_env):
        """``num_steps`` steps of the envs of ``venv``; returns replay rows ``[num_steps, E, ...]``."""

        def act_fn(env_state, step_key):
            if uniform:
                # Prefill with uniform actions, as Brax SAC does. The behaviour density
                # of U[-1, 1]^D is 2^-D.
                action = jax.random.uniform(step_key, (venv.num_envs, action_size), minval=-1.0, maxval=1.0)
                logp = jnp.full((venv.num_envs,), -action_size * jnp.log(2.0))
                if squash:  # store u = atanh(a): p_u(u) = p_a(a) |da/du| = 2^-D prod(1 - a^2)
                    action = jnp.clip(action, -UNIFORM_EDGE, UNIFORM_EDGE)
                    logp = logp + jnp.sum(jnp.log1p(-jnp.square(action)), axis=-1)
                    action = jnp.arctanh(action)
            else:
                action, logp = act(policy_params, env_state.obs_stats, env_state.obs, step_key)
            return action, to_env_action(action), logp

        env_state, u, stats = rollout_lib.unroll(venv, act_fn, env_state, key, num_steps)
        rows = ReplayRow(
            obs=u.obs, action=u.action, behaviour_log_prob=u.aux, reward=u.reward,
            discount=u.discount, done=u.done, next_obs=u.next_obs,
        )
        return env_state, rows, stats

    def trust_region(raw_duals: DualParams) -> tuple[LagrangePenalty, LagrangePenalty]:
        """The decoupled KL(pi_old || pi) bounds of the M-step (and of the parametric E-step)."""
        per_dim = config.per_dim_constraining
        return (LagrangePenalty(project(raw_duals.alpha_mean), config.epsilon_mean, per_dim),
                LagrangePenalty(project(raw_duals.alpha_std), config.epsilon_std, per_dim))

    def nonparametric_e_and_m_step(raw_duals, q_sampled, sampled, online_mean, online_std,
                                   target_mean, target_std, live, flat):
        """The non-parametric E-step (temperature dual, weights) and the weighted-likelihood M-step."""
        # E-step: q(a|x) proportional to pi_old(a|x) exp(Q(x,a)/eta) on the N samples,
        # at the states x'_t (their Q'(x', a~pi_old) samples also gave the bootstrap
        # above). A terminal x' is left out of the E- and M-step: the critic never
        # trains on a terminal state (episodes reset there), so its Q' is arbitrary.
        with jax.named_scope("e_step"):
            q_nb = q_sampled.reshape(num_samples, -1)  # [N, L*B]
            temperature = project(raw_duals.temperature)
            temperature_loss, e_extras = mpo_losses.temperature_loss(
                q_nb, temperature, config.epsilon, live, axis_name=dp.axis_name)
            m_weights = e_extras.normalized_weights
            sampled_nbd = sampled.reshape((num_samples, -1, action_size))
            e_metrics = {"dual/temperature": temperature, "kl/q_pi": e_extras.kl_q_pi}
            if config.action_penalization:
                # A second objective, the out-of-box cost, with its own E-step; the M-step fits the sum
                # of both objectives' weights (MO-MPO: the sum of the two weighted likelihoods).
                temperature_penalty = project(raw_duals.temperature_penalty)
                penalty_loss, p_extras = mpo_losses.temperature_loss(
                    mpo_losses.action_penalty(sampled_nbd), temperature_penalty, config.epsilon_penalty, live,
                    axis_name=dp.axis_name)
                temperature_loss = temperature_loss + penalty_loss
                m_weights = m_weights + p_extras.normalized_weights
                e_metrics.update({"dual/temperature_penalty": temperature_penalty, "kl/q_pi_penalty": p_extras.kl_q_pi})

        with jax.named_scope("m_step"):
            # M-step: fit the online policy to the weighted samples under KL(pi_old || pi) bounds.
            m_loss, m_extras = mpo_losses.decoupled_gaussian_m_step(
                m_weights,
                sampled_nbd,
                flat(online_mean), flat(online_std),
                jax.lax.stop_gradient(flat(target_mean)), jax.lax.stop_gradient(flat(target_std)),
                *trust_region(raw_duals), live, axis_name=dp.axis_name,
            )
        return m_loss, m_extras, temperature_loss, e_metrics

    use_n_step = config.critic_targets == "n_step"

    def n_step_windows(batch: ReplayRow):
        """The n-step windows of the batch's sequences (critic_targets="n_step"): reward sums,
        bootstrap factors gamma^m d_k and each window's last row k, all ``[L, B]``."""
        return returns_lib.n_step_windows(batch.reward * config.reward_scale, batch.discount, batch.done,
                                          jnp.asarray(config.discount, jnp.float32), config.n_step)

    def losses(params: Params, raw_duals: DualParams, target_params: Params, batch: ReplayRow,
               obs_stats, key, with_targets: bool = False):
        """One SGD step's objective on a batch of sequences ``[L, B, ...]``.

        ``with_targets`` (static; tests) also returns the critic's Retrace targets and
        the log importance ratios ``log pi_old(a_t|x_t) - log mu(a_t|x_t)``, ``[L, B]``.
        """
        chex.assert_rank(batch.reward, 2)
        obs = normalize(obs_stats, batch.obs)  # [L, B, O]
        next_obs = normalize(obs_stats, batch.next_obs)  # [L, B, O]

        # Target networks: pi_old for the E-step and importance weights, Q' for targets.
        # obs and next_obs go through each target network in ONE call (stacked on a
        # leading axis): half the kernel launches, the same numbers. At 512 rows per SGD
        # step the step is small enough that launches, not FLOPs, should set its time.
        with jax.named_scope("target_policy"):
            seq_len = obs.shape[0]
            both_mean, both_std = policy_apply(target_params.policy, jnp.concatenate([obs, next_obs], 0))
            target_mean_t, target_std_t = both_mean[:seq_len], both_std[:seq_len]  # pi_old(.|x_t)
            target_mean, target_std = both_mean[seq_len:], both_std[seq_len:]  # pi_old(.|x'_t), [L, B, D]
            log_rhos = gaussian_log_prob(batch.action, target_mean_t, target_std_t) - batch.behaviour_log_prob
            if parametric:  # its own noise; the non-parametric E-step keeps the key stream it always had
                key, e_key = jax.random.split(key)
            sample = lambda k, m, s: gaussian_sample(k, m, s, (num_samples,))
            sampled = dp.sample_global(sample, key, target_mean, target_std, in_axis=1, out_axis=2)  # [N, L, B, D]
        with jax.named_scope("critic"):
            # Q'(x_t, a_t) and Q'(x'_t, a~pi_old) for the N samples: rows [1 + N, L, B].
            q_obs = jnp.concatenate([obs[None], jnp.broadcast_to(next_obs, (num_samples,) + next_obs.shape)], 0)
            q_act = jnp.concatenate([batch.action[None], sampled], 0)
            if distributional:
                # One-step categorical targets: Z'(x'_t, .) is the mixture over the N samples of pi_old.
                probs = jax.lax.stop_gradient(jax.nn.softmax(critic_logits(target_params.critic, q_obs, q_act)))
                q_all = jnp.sum(probs * support, axis=-1)  # [1 + N, L, B]: the means the E-step reads
                q_sampled = q_all[1:]
                next_probs = jnp.mean(probs[1:], axis=0)  # [L, B, K]
                if use_n_step:  # Phi(R_t + gamma^m d_k Z'(x'_k)) at each window's last step k
                    reward_sum, bootstrap, last = n_step_windows(batch)
                    target_probs = categorical.categorical_td_targets(
                        reward_sum, bootstrap, jnp.take_along_axis(next_probs, last[..., None], axis=0), support, 1.0)
                else:
                    target_probs = categorical.categorical_td_targets(
                        batch.reward * config.reward_scale, batch.discount, next_probs, support,
                        config.discount)  # [L, B, K]
                targets = jnp.sum(target_probs * support, axis=-1)
                online_logits = critic_logits(params.critic, obs, batch.action)
                q_online = categorical.categorical_mean(online_logits, support)
                critic_loss = jnp.mean(categorical.categorical_cross_entropy(online_logits, target_probs))
                # Target mass on the outer atoms: the projection puts every return beyond the support
                # there, so a value well above 0 says [v_min, v_max] is too narrow for this env's returns.
                support_edge_mass = jnp.mean(target_probs[..., 0] + target_probs[..., -1])
            else:
                q_all = jax.lax.stop_gradient(critic_apply(target_params.critic, q_obs, q_act))
                q_target_t, q_sampled = q_all[0], q_all[1:]  # [L, B], [N, L, B]
                v_tp1 = jnp.mean(q_sampled, axis=0)  # E_{a~pi_old} Q'(x'_t, a)

                # Critic: regress every Q_k(x_t, a_t) on the same targets (from min_k Q'_k).
                if use_n_step:
                    reward_sum, bootstrap, last = n_step_windows(batch)
                    targets = reward_sum + bootstrap * jnp.take_along_axis(v_tp1, last, axis=0)
                else:
                    targets = returns_lib.retrace_targets(
                        batch.reward * config.reward_scale, batch.discount, batch.done,
                        q_target_t, v_tp1, log_rhos, config.discount, config.retrace_lambda,
                    )
                q_online_k = critics_apply(params.critic, obs, batch.action)  # [K, L, B]
                q_online = q_online_k[0]
                critic_loss = 0.5 * jnp.sum(jnp.mean(jnp.square(q_online_k - targets), axis=(1, 2)))

        flat = lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])  # [L, B, ...] -> [L*B, ...]
        # With devices > 1 each device holds a different number of live states, so the
        # masked means sum values and counts over devices (axis_name) before dividing.
        live = flat(batch.discount > 0)  # [L*B]
        with jax.named_scope("online_policy"):
            online_mean, online_std = policy_apply(params.policy, next_obs)
        if parametric:
            # Parametric E-step: E_pi[Q'(x', a)] by reparameterised samples of the online policy
            # (decoupled: the mean half moves the mean, the std half the std), under the same
            # KL(pi_old || pi) bounds as the M-step; the critic's parameters are held fixed.
            noise = dp.sample_global(lambda k, m, s: gaussian_sample(k, jnp.zeros_like(m), jnp.ones_like(s),
                                                                     (num_samples,)),
                                     e_key, target_mean, target_std, in_axis=1, out_axis=2)  # [N, L, B, D]
            a_mean, a_std = mpo_losses.decoupled_reparameterized_actions(
                noise.reshape((num_samples, -1, action_size)), flat(online_mean), flat(online_std),
                flat(target_mean), flat(target_std))
            frozen_critic = jax.lax.stop_gradient(target_params.critic)
            obs_2n = jnp.broadcast_to(flat(next_obs), (2 * num_samples,) + flat(next_obs).shape)
            q_reparam = critic_apply(frozen_critic, obs_2n, jnp.concatenate([a_mean, a_std], 0))  # [2N, L*B]
            temperature_loss, e_metrics = 0.0, {}
            m_loss, m_extras = mpo_losses.parametric_e_step(
                q_reparam[:num_samples], q_reparam[num_samples:],
                flat(online_mean), flat(online_std),
                jax.lax.stop_gradient(flat(target_mean)), jax.lax.stop_gradient(flat(target_std)),
                *trust_region(raw_duals), live, axis_name=dp.axis_name,
            )
        else:
            m_loss, m_extras, temperature_loss, e_metrics = nonparametric_e_and_m_step(
                raw_duals, q_sampled, sampled, online_mean, online_std, target_mean, target_std, live, flat)
        total = critic_loss + temperature_loss + m_loss
        with jax.named_scope("metrics"):
            metrics = {
                "loss/critic": critic_loss,
                "loss/temperature": jnp.asarray(temperature_loss, jnp.float32),
                "loss/policy_mean": m_extras.loss_policy_mean,
                "loss/policy_std": m_extras.loss_policy_std,
                "loss/alpha_mean": m_extras.mean.loss_alpha,
                "loss/alpha_std": m_extras.std.loss_alpha,
                "dual/alpha_mean": jnp.mean(project(raw_duals.alpha_mean)),
                "dual/alpha_std": jnp.mean(project(raw_duals.alpha_std)),
                "kl/mean": m_extras.mean.kl,
                "kl/std": m_extras.std.kl,
                "critic/q_mean": jnp.mean(q_online),
                "critic/target_mean": jnp.mean(targets),
                "policy/std_mean": jnp.mean(online_std),
                "policy/log_rho_mean": jnp.mean(log_rhos),
                # Mean components at (or, with a linear mean, beyond) the box edge: a tanh mean's
                # gradient there is < 2% of its peak, a linear one acts as the edge.
                "policy/mean_saturated": jnp.mean((jnp.abs(to_box(online_mean)) >= 0.99).astype(jnp.float32)),
                **e_metrics,
            }
            if distributional:
                metrics["critic/support_edge_mass"] = support_edge_mass
        if with_targets:
            return total, metrics, {"targets": targets, "log_rhos": log_rhos}
        # Means over this device's B / N sequences -> means over the global batch
        # (the masked E- and M-step terms are global already; pmean leaves them be).
        return dp.pmean((total, metrics))

    def update_target(target, online, sgd_steps, period: int):
        if period > 0:
            copy = (sgd_steps % period) == 0
            return jax.tree.map(lambda t, o: jnp.where(copy, o, t), target, online)
        return optax.incremental_update(online, target, config.target_update_tau)

    policy_period = config.target_update_period if config.policy_target_update_period is None \
        else config.policy_target_update_period

    def update_targets(target: Params, online: Params, sgd_steps) -> Params:
        """The critic target on ``target_update_period``, the policy anchor on its own period."""
        return Params(
            policy=update_target(target.policy, online.policy, sgd_steps, policy_period),
            critic=update_target(target.critic, online.critic, sgd_steps, config.target_update_period),
        )

    def sgd_step(state: TrainState, key) -> tuple[TrainState, dict]:
        # The named scopes label this step's parts in a profiler trace (benchmarks/profile.py).
        sample_key, loss_key = jax.random.split(key)
        with jax.named_scope("replay_sample"):
            if dp.sharded:
                batch = replay_lib.sample_sequences_sharded(
                    state.replay, sample_key, config.batch_sequences, config.sequence_length,
                    dp.axis_name, dp.num_devices,
                )
            else:
                batch = replay_lib.sample_sequences(
                    state.replay, sample_key, config.batch_sequences, config.sequence_length
                )
        grad_fn = jax.grad(losses, argnums=(0, 1), has_aux=True)
        (param_grads, dual_grads), metrics = grad_fn(
            state.params, state.duals, state.target_params, batch, state.env_state.obs_stats, loss_key
        )
        with jax.named_scope("optimizer"):
            # Each device's gradient of the global loss -> the global gradient (mpo_jax.parallel).
            param_grads, dual_grads = dp.pmean((param_grads, dual_grads))
            p_updates, p_opt = policy_opt.update(param_grads.policy, state.opt_states.policy, state.params.policy)
            c_updates, c_opt = critic_opt.update(param_grads.critic, state.opt_states.critic, state.params.critic)
            d_updates, d_opt = dual_opt.update(dual_grads, state.opt_states.duals, state.duals)
            params = Params(
                optax.apply_updates(state.params.policy, p_updates),
                optax.apply_updates(state.params.critic, c_updates),
            )
            duals = optax.apply_updates(state.duals, d_updates)
        sgd_steps = state.sgd_steps + 1
        with jax.named_scope("target_update"):
            target_params = update_targets(state.target_params, params, sgd_steps)
        with jax.named_scope("metrics"):
            metrics["grad/policy_norm"] = optax.tree.norm(param_grads.policy)
            metrics["grad/critic_norm"] = optax.tree.norm(param_grads.critic)
        state = state._replace(
            params=params, target_params=target_params, duals=duals,
            opt_states=OptStates(p_opt, c_opt, d_opt), sgd_steps=sgd_steps,
        )
        return state, metrics

    def iteration(state: TrainState, _) -> tuple[TrainState, dict]:
        key, rollout_key, sgd_key = jax.random.split(state.key, 3)
        with jax.named_scope("rollout"):
            env_state, rows, episodes = rollout(
                state.params.policy, state.env_state, rollout_key, config.unroll_length
            )
        with jax.named_scope("replay_insert"):
            replay = replay_lib.insert(state.replay, rows)
        state = state._replace(
            key=key,
            env_state=env_state,
            replay=replay,
            env_steps=state.env_steps + config.unroll_length * num_envs,
            iteration=state.iteration + 1,
        )
        state, metrics = jax.lax.scan(
            sgd_step, state, jax.random.split(sgd_key, config.sgd_steps_per_iteration)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics.update(rollout_lib.iteration_episode_metrics(dp.psum(episodes)))
        return state, metrics

    def train_chunk(state: TrainState) -> tuple[TrainState, dict]:
        state, metrics = jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)
        metrics, latest_return = rollout_lib.chunk_metrics(metrics, state.last_episode_return)
        state = state._replace(last_episode_return=latest_return)
        metrics["replay/size"] = (state.replay.filled * num_envs).astype(jnp.float32)
        return state, metrics

    def init(key: jax.Array) -> TrainState:
        key, policy_key, critic_key, env_key, prefill_key = jax.random.split(key, 5)
        dummy_obs = jnp.zeros((1, spec.obs_size), jnp.float32)
        dummy_action = jnp.zeros((1, action_size), jnp.float32)
        params = Params(
            policy_net.init(policy_key, dummy_obs),
            critic_net.init(critic_key, dummy_obs, dummy_action),
        )
        dual_shape = (action_size,) if config.per_dim_constraining else ()
        def dual(value, shape=()):
            return duals_lib.init_dual(value, shape, floor=config.dual_floor,
                                       parametrization=config.dual_parametrization)

        raw_duals = DualParams(dual(config.init_temperature), dual(config.init_alpha_mean, dual_shape),
                               dual(config.init_alpha_std, dual_shape),
                               dual(config.init_temperature) if config.action_penalization else None)
        opt_states = OptStates(
            policy_opt.init(params.policy), critic_opt.init(params.critic), dual_opt.init(raw_duals)
        )
        env_state = env.reset(env_key)
        example = ReplayRow(
            obs=env_state.obs, action=jnp.zeros((num_envs, action_size)),
            behaviour_log_prob=jnp.zeros((num_envs,)), reward=jnp.zeros((num_envs,)),
            discount=jnp.zeros((num_envs,)), done=jnp.zeros((num_envs,)), next_obs=env_state.obs,
        )
        replay = replay_lib.init_replay(jax.tree.map(lambda x: x.astype(jnp.float32), example), replay_rows)
        env_state, rows, prefill_episodes = rollout(
            params.policy, env_state, prefill_key, prefill_steps, uniform=True, venv=env
        )
        # Insert the prefill one unroll at a time so rows stay aligned with later inserts.
        rows = jax.tree.map(
            lambda x: x.reshape((prefill_steps // config.unroll_length, config.unroll_length) + x.shape[1:]),
            rows,
        )
        replay, _ = jax.lax.scan(lambda r, chunk: (replay_lib.insert(r, chunk), None), replay, rows)
        return TrainState(
            params=params,
            target_params=params,
            duals=raw_duals,
            opt_states=opt_states,
            replay=replay,
            env_state=env_state,
            key=key,
            env_steps=jnp.asarray(prefill_steps * num_envs, jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            sgd_steps=jnp.zeros((), jnp.int32),
            last_episode_return=rollout_lib.mean_episode_return(prefill_episodes, jnp.zeros(())),
        )

    def greedy_q_action(params: Params, obs, key):
        """The best of the policy mean and ``greedy_eval_samples`` policy samples under the critic."""
        mean, std = policy_apply(params.policy, obs)  # [E, D]
        samples = gaussian_sample(key, mean, std, (config.greedy_eval_samples,))  # [M, E, D]
        candidates = jnp.concatenate([mean[None], samples], 0)  # [M + 1, E, D]
        q = critic_apply(params.critic, jnp.broadcast_to(obs, candidates.shape[:2] + obs.shape[1:]), candidates)
        best = jnp.argmax(q, axis=0)  # [E]
        return jnp.take_along_axis(candidates, best[None, :, None], axis=0)[0]

    def evaluate(state: TrainState, key: jax.Array) -> dict:
        def policy_fn(obs):  # the deterministic action is to_box(mean)
            mean, std = policy_apply(state.params.policy, obs)
            return to_box(mean), std

        stats = state.env_state.obs_stats
        # Copies of every episode (same resets, same loop) act greedily on the critic (a return well
        # above the policy mean's says the actor lags what the critic already knows: actor-limited;
        # equal ones critic-limited) and with sampled actions, as the rollouts act.
        others = {}
        if config.greedy_eval_samples > 0:
            others["greedy_q"] = lambda obs, _policy_out, k: to_box(greedy_q_action(state.params, obs, k))
        if config.sampled_eval:
            # policy_out holds to_box(mean): the sample is drawn around the raw mean, as act() draws it.
            others["sampled"] = lambda obs, _policy_out, k: to_box(
                gaussian_sample(k, *policy_apply(state.params.policy, obs)))
        if not others:
            return evaluate_policy(eval_env, ops, policy_fn, stats, key)
        out, results = evaluate_policy_alongside(eval_env, ops, policy_fn, stats, key, list(others.values()))
        results = dict(zip(others, results))
        for name, result in results.items():
            out[f"eval/{name}_return_mean"] = result["return_mean"]
        if "sampled" in results:
            out["eval/sampled_return_std"] = results["sampled"]["return_std"]
        return out

    def state_specs(state: TrainState) -> TrainState:
        """Per-env leaves (replay columns, env state) split over devices, the rest replicated."""
        specs = parallel.replicated(state)
        replay = specs.replay._replace(data=jax.tree.map(lambda _: P(None, parallel.AXIS), state.replay.data))
        return specs._replace(replay=replay, env_state=parallel.env_state_specs(state.env_state))

    return Trainer(
        init=dp.jit_init(init, state_specs),
        train_chunk=dp.jit_chunk(train_chunk, state_specs),
        evaluate=jax.jit(evaluate),
        env_steps_per_chunk=config.iterations_per_chunk * config.unroll_length * num_envs,
        spec=spec,
        state_sharding=dp.state_sharding(state_specs),
        init_env_steps=prefill_steps * num_envs,
        internals={"losses": losses, "update_targets": update_targets, "policy_apply": policy_apply,
                   "critic_apply": critic_apply, "critics_apply": critics_apply, "critic_logits": critic_logits,
                   "greedy_q_action": greedy_q_action},
    )
