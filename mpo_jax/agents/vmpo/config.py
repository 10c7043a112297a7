"""V-MPO configuration: every key, its default, and where the default comes from.

"paper" = Song et al. 2019, "V-MPO: On-Policy Maximum a Posteriori Policy
Optimization for Discrete and Continuous Control" (hyper-parameter tables for the
control suite and for discrete tasks); "Brax PPO" = MuJoCo Playground's tuned
``brax_ppo_config``, the peer we benchmark against at the same batch shape.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from mpo_jax import duals
from mpo_jax.configs import ACTION_SQUASHES, check_minibatch_split, require


@dataclasses.dataclass(frozen=True)
class VMPOConfig:
    # Networks (static).
    policy_hidden_sizes: tuple[int, ...] = (256, 256, 256)  # policy MLP widths (paper: 256-unit MLPs for control)
    value_hidden_sizes: tuple[int, ...] = (256, 256, 256)  # value MLP widths
    shared_torso: bool = False  # one torso with a policy and a value head
    activation: str = "elu"  # hidden activation: elu, relu, swish, tanh or gelu
    init_std: float = 0.5  # Gaussian policies: std at initialisation above min_std (normalised action units)
    min_std: float = 1e-3  # floor on the Gaussian policy's std (the std starts at init_std + min_std)
    # Squash the Gaussian mean into the action box with tanh (False: a linear mean head; samples and the
    # mean are clipped to the box when they reach the env). A tanh mean pinned at +-1 has almost no
    # gradient (policy/mean_saturated tells how often it is there).
    tanh_mean: bool = True
    # How a Gaussian sample u reaches the action box: "clip" (clip(u, -1, 1)) or "tanh" (tanh(u): a
    # tanh-squashed Gaussian; the evaluation plays tanh(mean), the median of what is trained, where a
    # clipped policy's mean can part from the clipped samples it learns from). "tanh" needs
    # tanh_mean=False (the mean lives in the pre-squash space).
    action_squash: str = "clip"
    # "mlp": the heads read the torso's features of the observation alone. "lstm" (the paper's agent,
    # its Fig. 5b): the torso (policy_hidden_sizes) feeds an LSTM that also reads the previous action and
    # reward, and both heads read its output (needs shared_torso=True); the LSTM state is reset at
    # episode starts, carried across chunks and checkpointed, and the learner reruns the LSTM over each
    # rollout from the state the rollout started with (minibatches of whole env sequences). The value
    # then shares the network: popart=True keeps its gradient at the policy's scale (without it the
    # LSTM agent barely learnt builtin:cartpole_no_velocity, docs/notes/2026-12-24-vmpo-lstm.md).
    core: str = "mlp"
    lstm_size: int = 128  # LSTM units (core="lstm")

    # Batch shape (static).
    unroll_length: int = 32  # steps per env per iteration (Brax PPO tuned: 30; paper: 40 for control)
    n_step: int = 0  # bootstrap horizon; 0 = the rest of the unroll (paper: n-step targets, n = unroll)
    num_epochs: int = 16  # passes over each batch (Brax PPO tuned: 16)
    num_minibatches: int = 8  # minibatches per pass; the top-k selection is per minibatch
    iterations_per_chunk: int = 10  # iterations (rollout + SGD steps) compiled into one train_chunk call

    # Learning (floats, may be traced).
    discount: float = 0.99  # return discount
    reward_scale: float = 1.0  # rewards are multiplied by this before the targets
    learning_rate: float = 1e-3  # Adam, policy and value (Brax PPO tuned: 1e-3; paper: 1e-4 at billions of env steps)
    dual_learning_rate: float = 1e-2  # Adam on the temperature and the KL multipliers
    grad_norm_clip: float = 40.0  # global gradient-norm clip of the network update
    value_loss_scale: float = 0.5  # weight of the value loss in the total loss
    # T_target: copy the policy to the old/target policy every N SGD steps (paper: 10-100). One rollout
    # feeds num_epochs x num_minibatches SGD steps (128 by default), so the default re-anchors the KL 16
    # times per rollout and the policy may move up to ~16 x epsilon_alpha_* from the one that collected
    # the data; its fit target, psi on that data, stays fixed within the rollout. num_epochs x
    # num_minibatches keeps the paper's anchor (the behaviour policy) throughout.
    target_update_period: int = 8
    top_fraction: float = 0.5  # paper: top half of the advantages

    # E-step dual (temperature) and M-step duals (KL multipliers).
    epsilon_eta: float = 0.1  # paper, control suite: 0.1 (discrete tasks: 0.01-0.02)
    init_temperature: float = 1.0  # paper: eta_init = 1
    epsilon_alpha: float = 0.01  # categorical policies (paper: 0.005-0.01)
    epsilon_alpha_mean: float = 0.01  # Gaussian mean (paper: 0.005-0.01)
    epsilon_alpha_std: float = 5e-5  # Gaussian std (paper: 1e-6-5e-5 range)
    init_alpha: float = 5.0  # paper: alpha_init = 5
    init_alpha_std: float = 5.0  # Gaussian std multiplier at initialisation
    per_dim_constraining: bool = False  # paper: one KL_mu and one KL_Sigma over the whole action (True: one per dimension)
    dual_floor: float = 1e-8  # smallest value of every dual (added to its projection)
    # How the raw duals map to eta, alpha > 0 (mpo_jax.duals): "log" = exp(raw) + floor, so Adam changes
    # them by ~dual_learning_rate *relative* per step; "softplus" (MPO's, Acme's) by ~that *absolute*,
    # which is too slow for a multiplier that must grow tenfold (docs/notes/2026-12-17-vmpo-log-duals.md).
    dual_parametrization: str = "log"

    # PopArt value normalisation (van Hasselt et al. 2016; used by V-MPO for multi-task).
    popart: bool = False  # normalise the value targets with PopArt, preserving the unnormalised outputs
    popart_step_size: float = 3e-4  # step size of PopArt's running mean and variance

    # Evaluation.
    # Evaluation also runs the *sampled* policy (eval/sampled_return_mean, same resets and key as the
    # policy mean's eval/return_mean): a mean-action return far below it says the mean is a poor
    # deterministic policy while the Gaussian around it is fine. The sampled episodes step in the same
    # loop as the mean's, so the evaluation batch is twice as wide, not twice as long.
    sampled_eval: bool = True

    # Values for fields added after runs were saved without them (mpo_jax.configs.saved_defaults):
    # a run directory or checkpoint record without ``dual_parametrization`` was trained with softplus.
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {"dual_parametrization": "softplus"}

    def __post_init__(self):
        def need(cond: bool, field: str, allowed: str):
            require(self, cond, field, allowed)

        for f in ("policy_hidden_sizes", "value_hidden_sizes"):
            sizes = getattr(self, f)
            need(len(sizes) >= 1 and all(int(s) >= 1 for s in sizes), f, "a non-empty tuple of positive ints")
        need(self.activation in ("elu", "relu", "swish", "tanh", "gelu"), "activation", "elu, relu, swish, tanh, gelu")
        need(self.core in ("mlp", "lstm"), "core", "mlp, lstm")
        need(int(self.lstm_size) >= 1, "lstm_size", ">= 1")
        if self.core == "lstm":
            need(self.shared_torso, "shared_torso",
                 "True with core='lstm' (one torso and LSTM feed the policy and the value heads)")
        need(self.action_squash in ACTION_SQUASHES, "action_squash", ", ".join(ACTION_SQUASHES))
        need(self.action_squash != "tanh" or not self.tanh_mean, "tanh_mean",
             "False with action_squash='tanh' (the mean is squashed with the samples; a tanh mean would "
             "keep it within tanh(+-1))")
        need(self.init_std > 0, "init_std", "> 0")
        need(0 <= self.min_std < self.init_std, "min_std", "0 <= min_std < init_std")
        for f in ("unroll_length", "num_epochs", "num_minibatches", "iterations_per_chunk", "target_update_period"):
            need(int(getattr(self, f)) >= 1, f, ">= 1")
        need(0 <= self.n_step <= self.unroll_length, "n_step", f"0 (whole unroll) .. unroll_length ({self.unroll_length})")
        need(0.0 <= self.discount <= 1.0, "discount", "[0, 1]")
        need(0.0 < self.top_fraction <= 1.0, "top_fraction", "(0, 1]")
        for f in ("reward_scale", "learning_rate", "dual_learning_rate", "grad_norm_clip", "value_loss_scale",
                  "epsilon_eta", "init_temperature", "epsilon_alpha", "epsilon_alpha_mean", "epsilon_alpha_std",
                  "init_alpha", "init_alpha_std", "dual_floor", "popart_step_size"):
            need(getattr(self, f) > 0, f, "> 0")
        need(self.popart_step_size < 1, "popart_step_size", "(0, 1)")
        need(self.dual_parametrization in duals.PARAMETRIZATIONS, "dual_parametrization",
             ", ".join(duals.PARAMETRIZATIONS))

    def validate_for_env(self, num_envs: int) -> None:
        check_minibatch_split(num_envs, self.unroll_length, self.num_minibatches, "num_minibatches")


# Fields make_trainer only feeds into arithmetic, so a sweep may vmap runs that differ in them
# (tests/sweep/test_vmappable.py traces them all at once). Not top_fraction: it decides how many
# samples are kept, a shape; nor network sizes, batch shapes, integer periods or booleans.
VMAPPABLE_FIELDS: frozenset[str] = frozenset({
    "discount", "reward_scale", "learning_rate", "dual_learning_rate", "grad_norm_clip", "value_loss_scale",
    "epsilon_eta", "init_temperature", "epsilon_alpha", "epsilon_alpha_mean", "epsilon_alpha_std",
    "init_alpha", "init_alpha_std", "popart_step_size",
})


def default_run_overrides() -> dict[str, Any]:
    return {
        "env": "brax:inverted_pendulum",
        "num_envs": 64,
        "total_env_steps": 300_000,
        "eval_num_envs": 8,
        "log_every_env_steps": 10_000,
        "eval_every_env_steps": 20_000,
        "checkpoint_every_env_steps": 100_000,
    }


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
        "run": {},
        "algo": {
            "policy_hidden_sizes": (64, 64),
            "value_hidden_sizes": (64, 64),
            "unroll_length": 16,
            "num_epochs": 4,
            "num_minibatches": 4,
            "learning_rate": 1e-3,
            # A tighter E-step bound than the paper's 0.1: as fast to the ceiling of
            # builtin:cartpole_swingup and builtin:pendulum; its fewer evaluation drops were within what
            # chance gives 3 seeds (benchmarks/RESULTS.md, "V-MPO's collapses ..."). The gpu preset keeps
            # 0.1 (on dmc:CheetahRun 0.02 did not drop less).
            "epsilon_eta": 0.02,
        },
    },
    # At 2048 envs a chunk is 655k env steps and takes about as long as one evaluation, whose
    # 1000-step episode loop costs the same at any batch on a GPU: evaluating every 4M steps
    # (every sixth chunk or so) keeps evaluation near a tenth of the wall time or below.
    "gpu": {"run": {"num_envs": 2048, "eval_every_env_steps": 4_000_000}, "algo": {}},
}
