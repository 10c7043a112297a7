"""MPO configuration: every key, its default, and where the default comes from.

Sources: "paper" = Abdolmaleki et al. 2018 (MPO) and its follow-up "Relative
Entropy Regularized Policy Iteration" (2018, decoupled mean/std constraints);
"Acme" = DeepMind Acme's JAX MPO agent (``acme/agents/jax/mpo``), the
best-maintained public implementation; "Brax SAC" = MuJoCo Playground's tuned
``brax_sac_config`` for the DM Control Suite, the peer we benchmark against at
the same update-to-data ratio.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

from mpo_jax import duals
from mpo_jax.configs import ACTION_SQUASHES, require
from mpo_jax.networks import LAYER_NORMS

E_STEPS = ("nonparametric", "parametric")
CRITIC_TARGETS = ("retrace", "n_step")


@dataclasses.dataclass(frozen=True)
class MPOConfig:
    # Networks (static: they decide shapes).
    policy_hidden_sizes: tuple[int, ...] = (256, 256, 256)  # policy MLP widths (Acme: (256, 256, 256))
    critic_hidden_sizes: tuple[int, ...] = (256, 256, 256)  # critic MLP widths (Acme: (512, 512, 256))
    activation: str = "elu"  # hidden activation: elu (Acme's LayerNormMLP), relu, swish, tanh or gelu
    init_std: float = 0.5  # policy std at initialisation, in normalised action units (Acme: 0.3-0.7)
    min_std: float = 1e-4  # floor on the policy std
    tanh_mean: bool = True  # squash the mean into the action box (False: linear mean, Acme's choice)
    # How a Gaussian sample u becomes an action in the box: "clip" (the env and the critic see
    # clip(u, -1, 1)) or "tanh" (a = tanh(u), SAC's squashed Gaussian; needs tanh_mean=False). With
    # "tanh" the E- and M-steps, the KL bounds and the Retrace ratios all live in u's space, where
    # they are exact: tanh is a bijection, so KLs are unchanged by it and its Jacobian cancels in
    # the density ratios and does not depend on the policy's parameters.
    action_squash: str = "clip"
    # "first": layer norm + tanh after the first layer only (Acme's LayerNormMLP); "all": layer norm
    # after every hidden layer (Brax/Playground SAC's critic), which tolerates higher critic learning rates.
    critic_layer_norm: str = "first"
    policy_layer_norm: str = "first"  # the same choice for the policy torso
    # Independent critics; with 2 (SAC, TD3) the Retrace targets and the E-step use the minimum of the
    # target critics, which counters the over-estimation a max-seeking E-step feeds on.
    num_critics: int = 1
    # "scalar": Q regressed on critic_targets; "categorical": a return distribution on num_atoms atoms
    # spread over [v_min, v_max] (C51; Acme's DMPO), trained by cross-entropy to projected targets
    # r + gamma Z'(x', a' ~ pi_old) (one-step; n-step with critic_targets="n_step") from every step of the
    # sampled sequences. The
    # support must cover the discounted returns: DM Control's rewards in [0, 1] at discount 0.99 give [0, 100].
    critic_type: str = "scalar"
    num_atoms: int = 51  # atoms of the categorical critic (Acme DMPO: 51)
    v_min: float = -150.0  # lowest atom (Acme DMPO, control suite)
    v_max: float = 150.0  # highest atom
    # Start the categorical critic's distribution on the atom nearest 0 instead of spread over the support.
    categorical_init_at_zero: bool = True

    # Sampling / batching (static).
    num_samples: int = 20  # N actions sampled per state for the E-step (Acme: 20; paper: 20-128)
    batch_sequences: int = 64  # B sequences per SGD step
    sequence_length: int = 8  # L steps per sequence (Retrace horizon); B*L = 512 = Brax SAC batch
    unroll_length: int = 1  # env steps per iteration (all envs)
    sgd_steps_per_iteration: int = 8  # 8 SGD steps per env step, as Brax SAC's grad_updates_per_step
    iterations_per_chunk: int = 250  # iterations compiled into one train_chunk call
    replay_capacity: int = 1_000_000  # transitions (Acme: 1M)
    min_replay_size: int = 8192  # transitions collected before learning (Brax SAC: 8192)

    # Critic (float hyper-parameters: may be traced / vmapped).
    discount: float = 0.99  # Acme, Brax SAC
    retrace_lambda: float = 0.95  # Acme's retrace_lambda
    # What the critic regresses on. "retrace": Retrace(lambda) over each sampled sequence, corrected by
    # the importance ratios pi_old / mu (the categorical critic: one-step targets, Retrace's corrections
    # being defined for expected values only). "n_step": uncorrected n-step returns, the first n_step
    # rewards of the sequence from each step (fewer near the sequence's end and at episode ends) plus the
    # discounted E_{pi_old} Q' (or Z') where the window ends, for both critic types (Acme's default,
    # n = 5: faster reward propagation, biased towards the returns of the policies that filled the replay).
    critic_targets: str = "retrace"
    n_step: int = 5  # the window of critic_targets="n_step" (Acme: 5); <= sequence_length
    reward_scale: float = 1.0  # rewards are multiplied by this before the targets
    critic_learning_rate: float = 3e-4  # Adam on the critic (Acme: 1e-4)
    target_update_period: int = 100  # hard target copy every N SGD steps (Acme: 100); 0 = Polyak
    target_update_tau: float = 0.005  # Polyak rate when target_update_period == 0
    # The policy anchor pi_old (E-step samples, KL trust region): copied every N SGD steps, 0 = Polyak at
    # target_update_tau, None = on the critic's schedule (Acme: both every 100 steps). The trust region
    # bounds each SGD step's move away from the anchor, so the anchor's period sets how far the policy can
    # move per env step.
    policy_target_update_period: int | None = None

    # E-step (non-parametric q, temperature dual).
    # "nonparametric": q ∝ pi_old exp(Q/eta) on the N samples, then the weighted-likelihood M-step;
    # "parametric": q is the policy, improved by reparameterised gradients of E_pi[Q'] under the
    # decoupled mean / std bounds (the seed's Algorithm 3; mpo_jax.losses.mpo.parametric_e_step),
    # no temperature and no separate M-step.
    e_step: str = "nonparametric"
    epsilon: float = 0.1  # bound on KL(q||pi) of the E-step (paper, Acme: 0.1)
    # The E-step temperature eta at initialisation (Acme: 10, from which the E-step starts slack;
    # docs/notes/2026-12-21-mpo-dual-defaults.md).
    init_temperature: float = 1.0

    # M-step (decoupled KL constraints).
    epsilon_mean: float = 0.0025  # bound on the mean part of KL(pi_old||pi) (Acme: 0.0025; paper range 0.0025-0.1)
    # Bound on the std part of KL(pi_old||pi) (Acme: 1e-6, which holds the std near init_std; paper
    # range 1e-6-5e-4).
    epsilon_std: float = 1e-4
    init_alpha_mean: float = 10.0  # multiplier of the mean constraint at initialisation (Acme: 10)
    # Multiplier of the std constraint at initialisation (Acme: 1000; a softplus dual moves ~0.01 per
    # Adam step, too slowly to come down from 1000 to what epsilon_std=1e-4 needs). Acme's three dual
    # settings: --set init_temperature=10 --set epsilon_std=1e-6 --set init_alpha_std=1000.
    init_alpha_std: float = 10.0
    per_dim_constraining: bool = True  # Acme: one multiplier per action dimension
    # MO-MPO's action penalisation (Acme's default on the control suite): a second E-step on the
    # out-of-box cost -||a - clip(a)|| with its own temperature and bound epsilon_penalty, whose weights
    # are added to the M-step's. It keeps a linear mean (tanh_mean=False) inside the box.
    action_penalization: bool = False
    epsilon_penalty: float = 1e-3  # KL bound of the penalty's E-step (Acme: 0.001)
    policy_learning_rate: float = 3e-4  # Adam on the policy (Acme: 1e-4)
    dual_learning_rate: float = 1e-2  # Adam on the temperature(s) and multipliers (Acme: 1e-2)
    dual_floor: float = 1e-8  # duals are softplus(raw) + floor (or exp(raw) + floor, below)
    # How the raw duals map to eta, alpha > 0 (mpo_jax.duals): "softplus" (Acme) or "log" (exp(raw) +
    # floor: Adam moves the duals by a relative amount per step; V-MPO's default, prone to runaway
    # multipliers in MPO: docs/notes/2026-12-21-mpo-dual-defaults.md).
    dual_parametrization: str = "softplus"
    grad_norm_clip: float = 40.0  # global gradient-norm clip of the policy and critic updates (Acme: 40)
    # Run the policy's and the critic's clip + Adam on one flat vector each (optax.flatten): the same
    # maths (the norm's sum in another order) in fewer kernels per SGD step; the optimiser state is then
    # one vector per network, so a run keeps the layout it started with.
    flat_optimizer: bool = False

    # Evaluation.
    # Evaluation also acts greedily on the critic (the best of the mean and this many policy samples,
    # eval/greedy_q_return_mean): the gap to the mean's return tells an actor that lags its critic. 0: off.
    greedy_eval_samples: int = 64
    # Evaluation also acts with actions sampled from the policy, as the rollouts do
    # (eval/sampled_return_mean, the same resets): a mean's return far below it says the mean is a
    # poor deterministic policy while the Gaussian around it is not.
    sampled_eval: bool = True

    # What a key missing from a run saved before it existed was trained with.
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {"sampled_eval": False}

    def __post_init__(self):
        def need(cond: bool, field: str, allowed: str):
            require(self, cond, field, allowed)

        for f in ("policy_hidden_sizes", "critic_hidden_sizes"):
            sizes = getattr(self, f)
            need(len(sizes) >= 1 and all(int(s) >= 1 for s in sizes), f, "a non-empty tuple of positive ints")
        need(self.activation in ("elu", "relu", "swish", "tanh", "gelu"), "activation", "elu, relu, swish, tanh, gelu")
        for f in ("critic_layer_norm", "policy_layer_norm"):
            need(getattr(self, f) in LAYER_NORMS, f, ", ".join(LAYER_NORMS))
        need(int(self.num_critics) in (1, 2), "num_critics", "1 or 2")
        need(self.action_squash in ACTION_SQUASHES, "action_squash", ", ".join(ACTION_SQUASHES))
        need(self.e_step in E_STEPS, "e_step", ", ".join(E_STEPS))
        need(self.e_step == "nonparametric" or not self.action_penalization, "action_penalization",
             "false with e_step='parametric' (the penalty is an E-step objective of the non-parametric E-step)")
        need(self.action_squash != "tanh" or not self.tanh_mean, "tanh_mean",
             "false with action_squash='tanh' (the samples are squashed; a tanh mean would keep "
             "the deterministic action inside [-0.76, 0.76])")
        need(self.action_squash != "tanh" or not self.action_penalization, "action_penalization",
             "false with action_squash='tanh' (tanh keeps every action inside the box: nothing to penalise)")
        need(self.critic_type in ("scalar", "categorical"), "critic_type", "scalar, categorical")
        need(self.critic_targets in CRITIC_TARGETS, "critic_targets", ", ".join(CRITIC_TARGETS))
        need(isinstance(self.n_step, int) and not isinstance(self.n_step, bool) and self.n_step >= 1,
             "n_step", "an int >= 1")
        need(self.critic_targets != "n_step" or self.n_step <= self.sequence_length, "n_step",
             f"<= sequence_length ({self.sequence_length}): a window lies inside one sampled sequence")
        need(self.critic_type == "scalar" or self.num_critics == 1, "num_critics",
             "1 with critic_type='categorical'")
        need(int(self.num_atoms) >= 2, "num_atoms", ">= 2")
        need(self.v_max > self.v_min, "v_max", f"> v_min ({self.v_min})")
        need(self.policy_target_update_period is None or self.policy_target_update_period >= 0,
             "policy_target_update_period", ">= 0 (0 selects Polyak averaging) or None (the critic's schedule)")
        need(self.init_std > 0, "init_std", "> 0")
        need(0 <= self.min_std < self.init_std, "min_std", "0 <= min_std < init_std")
        for f in ("num_samples", "batch_sequences", "sequence_length", "unroll_length",
                  "sgd_steps_per_iteration", "iterations_per_chunk", "replay_capacity"):
            need(int(getattr(self, f)) >= 1, f, ">= 1")
        need(self.min_replay_size >= 1, "min_replay_size", ">= 1")
        need(self.greedy_eval_samples >= 0, "greedy_eval_samples", ">= 0 (0: no greedy-critic evaluation)")
        need(self.min_replay_size <= self.replay_capacity, "min_replay_size", f"<= replay_capacity ({self.replay_capacity})")
        need(0.0 <= self.discount <= 1.0, "discount", "[0, 1]")
        need(0.0 <= self.retrace_lambda <= 1.0, "retrace_lambda", "[0, 1]")
        need(self.reward_scale > 0, "reward_scale", "> 0")
        need(self.target_update_period >= 0, "target_update_period", ">= 0 (0 selects Polyak averaging)")
        need(0.0 < self.target_update_tau <= 1.0, "target_update_tau", "(0, 1]")
        for f in ("epsilon", "epsilon_mean", "epsilon_std", "init_temperature", "init_alpha_mean",
                  "init_alpha_std", "critic_learning_rate", "policy_learning_rate",
                  "dual_learning_rate", "dual_floor", "grad_norm_clip", "epsilon_penalty"):
            need(getattr(self, f) > 0, f, "> 0")
        need(self.dual_parametrization in duals.PARAMETRIZATIONS, "dual_parametrization",
             ", ".join(duals.PARAMETRIZATIONS))

    def validate_for_env(self, num_envs: int) -> None:
        """Checks that depend on the env batch; raises before anything compiles."""
        rows = self.replay_rows(num_envs)
        # Rows per env must hold the prefill (>= one sequence), in whole unrolls.
        needed = self.prefill_steps(num_envs)
        if rows < self.sequence_length:
            raise ValueError(
                f"replay_capacity={self.replay_capacity} gives {rows} rows per env with "
                f"num_envs={num_envs} (rounded down to whole unrolls of {self.unroll_length}), fewer than "
                f"sequence_length={self.sequence_length}; raise replay_capacity to at least {needed * num_envs}"
            )
        if needed > rows:
            raise ValueError(
                f"min_replay_size={self.min_replay_size} does not fit in the replay "
                f"({rows} rows x {num_envs} envs); raise replay_capacity to at least {needed * num_envs}"
            )

    def replay_rows(self, num_envs: int) -> int:
        """Rows per env, rounded down to a multiple of ``unroll_length``."""
        rows = self.replay_capacity // num_envs
        return (rows // self.unroll_length) * self.unroll_length

    def prefill_steps(self, num_envs: int) -> int:
        """Env steps (of all envs) collected before learning, a multiple of the unroll."""
        steps = max(-(-self.min_replay_size // num_envs), self.sequence_length)
        return -(-steps // self.unroll_length) * self.unroll_length


# Fields make_trainer only feeds into arithmetic, so a sweep may vmap runs that differ in them
# (tests/sweep/test_vmappable.py traces them all at once). Not network sizes, batch shapes,
# integer periods, booleans, init_std / min_std (flax module attributes) or dual_floor (eager checks).
VMAPPABLE_FIELDS: frozenset[str] = frozenset({
    "discount", "retrace_lambda", "reward_scale", "critic_learning_rate", "target_update_tau", "epsilon",
    "init_temperature", "epsilon_mean", "epsilon_std", "init_alpha_mean", "init_alpha_std",
    "policy_learning_rate", "dual_learning_rate", "grad_norm_clip", "epsilon_penalty",
})


# Above this mean target mass on the categorical critic's outer atoms the run is told its
# support is too narrow (returns inside the support put ~0 there).
SUPPORT_EDGE_MASS_LIMIT = 0.01


def advice(config: "MPOConfig", metrics: Mapping[str, float]) -> tuple[str, str] | None:
    """A note for the run loop (topic, text) when the categorical critic's support clips the targets."""
    mass = metrics.get("critic/support_edge_mass")
    if config.critic_type != "categorical" or mass is None or not mass > SUPPORT_EDGE_MASS_LIMIT:
        return None
    q = metrics.get("critic/q_mean")
    seen = f" (mean Q {q:.1f})" if q is not None else ""
    return "critic_support", (f"{100 * mass:.1f}% of the categorical critic's target mass lies on the outer atoms of "
            f"[v_min, v_max] = [{config.v_min:g}, {config.v_max:g}]{seen}: the returns leave the support; "
            "widen it (--set v_min=... v_max=...), scale the rewards (reward_scale) or use critic_type=scalar")


def prefill_note(config: "MPOConfig", num_envs: int) -> str:
    """Why ``init`` collects env steps before the first update: the replay prefill."""
    per_env = -(-config.min_replay_size // num_envs)
    if per_env >= config.sequence_length:
        return f"min_replay_size={config.min_replay_size} rounded up to whole unrolls of {num_envs} envs"
    return f"one sequence_length={config.sequence_length} per env, rounded up to whole unrolls, for {num_envs} envs"


def default_run_overrides() -> dict[str, Any]:
    """Run settings for a bare ``mpo-jax train``: a real MJX task (Brax's inverted
    pendulum on the MJX backend) that MPO solves in minutes even on 2 CPU cores."""
    return {
        "env": "brax:inverted_pendulum",
        "num_envs": 16,
        "total_env_steps": 150_000,
        "eval_num_envs": 8,
        "log_every_env_steps": 6_400,
        "eval_every_env_steps": 12_800,
        "checkpoint_every_env_steps": 50_000,
    }


# Named bundles of overrides, applied under the user's ``--set`` values. ``cpu``
# shrinks networks and batches so one SGD step costs milliseconds on a laptop CPU
# and raises the update-to-data ratio so learning is visible within minutes (the bare run's
# figures: benchmarks/RESULTS.md); ``gpu`` keeps the paper-sized networks at Brax SAC's
# batch shape (128 envs, 8 SGD steps of 512 samples per env step) with the critic and
# trust region measured best on DM Control CheetahRun (benchmarks/RESULTS.md, "MPO's gpu preset
# ... and Brax SAC"): a categorical critic (51 atoms on [-150, 150], which holds DM Control's
# returns at discount 0.99) trained on uncorrected 5-step returns, critic lr 1e-3 and
# epsilon_mean 0.05. On a task whose discounted returns leave [-150, 150] set v_min / v_max
# (the run says so when the targets pile up on the outer atoms) or critic_type="scalar".
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
        "run": {},
        "algo": {
            "policy_hidden_sizes": (64, 64),
            "critic_hidden_sizes": (128, 128),
            "num_samples": 16,
            "batch_sequences": 32,
            "sequence_length": 4,
            "unroll_length": 4,
            "sgd_steps_per_iteration": 8,
            "iterations_per_chunk": 50,
            "replay_capacity": 200_000,
            "min_replay_size": 2_000,
            "epsilon_mean": 0.01,
            "critic_learning_rate": 1e-3,
            "policy_learning_rate": 1e-3,
            "target_update_period": 0,
            "target_update_tau": 0.01,
            # A linear mean (the Gaussian sample clipped to the box): ahead of the tanh mean on every
            # CPU task measured (benchmarks/RESULTS.md, "MPO's cpu preset: the policy mean").
            "tanh_mean": False,
        },
    },
    "gpu": {
        "run": {"num_envs": 128},
        "algo": {
            "critic_type": "categorical",
            "critic_targets": "n_step",
            "n_step": 5,
            "critic_learning_rate": 1e-3,
            "epsilon_mean": 0.05,
        },
    },
}
