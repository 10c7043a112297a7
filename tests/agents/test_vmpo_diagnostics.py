"""V-MPO diagnostics against known answers: the sampled-action evaluation, the saturation and
clipping fractions, the policy's drift over a chunk, the value's explained variance, and the
state layout they must leave as it was."""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.agents.policy_ops import make_policy_ops
from mpo_jax.agents.vmpo import VMPOConfig, make_trainer
from mpo_jax.agents.vmpo.networks import VMPONet
from mpo_jax.agents.vmpo.train import saturated_fraction
from mpo_jax.envs import evaluate_episodes, make_env
from mpo_jax.running_stats import normalize

TINY = dict(
    policy_hidden_sizes=(32, 32),
    value_hidden_sizes=(32, 32),
    unroll_length=8,
    num_epochs=2,
    num_minibatches=2,
    iterations_per_chunk=3,
)


def _trainer(config, task="builtin:point_mass", num_envs=8, eval_envs=4):
    return make_trainer(config, make_env(task, num_envs), make_env(task, eval_envs))


def _with_head(state, name, kernel=0.0, bias=0.0):
    """``state`` with the policy's Dense ``name`` head (``mean`` or ``std``) set to constants."""
    params = state.params["params"]
    head = {"kernel": jnp.full_like(params[name]["kernel"], kernel), "bias": jnp.full_like(params[name]["bias"], bias)}
    new = dict(state.params, params=dict(params, **{name: head}))
    # Separate buffers: train_chunk donates the state.
    return state._replace(params=new, target_params=jax.tree.map(jnp.copy, new))


def _layout(state):
    rows = [f"{jax.tree_util.keystr(p)} {tuple(x.shape)} {x.dtype}"
            for p, x in jax.tree_util.tree_flatten_with_path(state)[0]]
    return len(rows), hashlib.sha256("\n".join(rows).encode()).hexdigest()


# (number of leaves, sha256 of the "path shape dtype" rows) of jax.eval_shape(init) for the TINY
# config, recorded at commit 5de9ecf, before the diagnostics existed: checkpoints written then
# must still restore.
LAYOUT_BEFORE_DIAGNOSTICS = {
    "builtin:point_mass": (100, "80fd9bb4d17a0c223f665500af2f518630624b94865d6b0117b2a6ff928b014b"),
    "builtin:catch": (90, "523462fddf4fb26c2d47541294b80a88f3b0e555ebf4bee4d758d9143064d15a"),
}


@pytest.mark.parametrize("task", sorted(LAYOUT_BEFORE_DIAGNOSTICS))
@pytest.mark.parametrize("extra", [{}, {"sampled_eval": False, "tanh_mean": False}])
def test_state_layout_is_unchanged(task, extra):
    trainer = _trainer(VMPOConfig(**TINY, **extra), task)
    assert _layout(jax.eval_shape(trainer.init, jax.random.PRNGKey(0))) == LAYOUT_BEFORE_DIAGNOSTICS[task]


def test_sampled_evaluation_equals_the_mean_one_at_zero_std_and_differs_at_init():
    trainer = _trainer(VMPOConfig(**TINY, min_std=0.0))
    state = trainer.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(3)
    at_init = {k: float(v) for k, v in trainer.evaluate(state, key).items()}
    # std = softplus(-200) * c + min_std = 0 exactly in float32: every sample is the mean.
    collapsed = {k: float(v) for k, v in trainer.evaluate(_with_head(state, "std", 0.0, -200.0), key).items()}
    assert collapsed["eval/sampled_return_mean"] == collapsed["eval/return_mean"]
    assert collapsed["eval/sampled_return_std"] == collapsed["eval/return_std"]
    # Same resets and the same mean policy: the mean-action evaluation does not see the std at all.
    assert collapsed["eval/return_mean"] == at_init["eval/return_mean"]
    assert at_init["eval/sampled_return_mean"] != at_init["eval/return_mean"]  # std 0.5: other actions


@pytest.mark.parametrize("task", ["builtin:point_mass", "builtin:catch"])
def test_one_evaluation_loop_gives_the_numbers_of_separate_mean_and_sampled_evaluations(task):
    """The mean-action and the sampled-action episodes share one episode loop; each must equal
    an evaluation of its own with the same key (the same resets and step keys)."""
    trainer = _trainer(VMPOConfig(**TINY), task)
    state, _ = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))  # statistics no longer identity
    key = jax.random.PRNGKey(3)
    folded = trainer.evaluate(state, key)
    net, ops, eval_env = trainer.internals["net"], make_policy_ops(trainer.spec), make_env(task, 4)
    policy = lambda obs: net.apply(state.params, normalize(state.env_state.obs_stats, obs), method=VMPONet.policy)
    mean = evaluate_episodes(eval_env, lambda obs, k: ops.to_env_action(ops.mode(policy(obs))), key)
    sampled = evaluate_episodes(eval_env, lambda obs, k: ops.to_env_action(ops.sample(policy(obs), k)), key)
    expected = {"eval/return_mean": mean["return_mean"], "eval/return_std": mean["return_std"],
                "eval/return_min": jnp.min(mean["returns"]), "eval/return_max": jnp.max(mean["returns"]),
                "eval/length_mean": mean["length_mean"], "eval/sampled_return_mean": sampled["return_mean"],
                "eval/sampled_return_std": sampled["return_std"]}
    assert sorted(folded) == sorted(expected)
    for name, value in expected.items():
        np.testing.assert_allclose(float(folded[name]), float(value), rtol=1e-6, err_msg=name)


def test_sampled_evaluation_can_be_switched_off():
    trainer = _trainer(VMPOConfig(**TINY, sampled_eval=False))
    out = trainer.evaluate(trainer.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    assert "eval/return_mean" in out and not any(k.startswith("eval/sampled") for k in out)


def test_saturated_fraction_on_a_hand_built_batch():
    mean = jnp.array([[0.995, 0.5], [-0.99, -0.98], [1.0, 0.0], [0.989, -1.0]])
    assert float(saturated_fraction(mean)) == pytest.approx(4 / 8)
    assert float(saturated_fraction(mean, edge=0.98)) == pytest.approx(6 / 8)


def test_linear_mean_head_is_not_squashed():
    obs = jnp.zeros((3, 4))
    for tanh_mean, expected in ((True, np.tanh(3.0)), (False, 3.0)):
        net = VMPONet(False, 2, (8,), (8,), False, "elu", 0.5, 1e-3, tanh_mean)
        params = net.init(jax.random.PRNGKey(0), obs)
        p = params["params"]
        p = dict(p, mean={"kernel": jnp.zeros_like(p["mean"]["kernel"]), "bias": jnp.full((2,), 3.0)})
        mean, _ = net.apply({"params": p}, obs, method=VMPONet.policy)
        np.testing.assert_allclose(mean, expected, rtol=1e-6)


@pytest.mark.parametrize("tanh_mean, squash, bias, saturated, clipped", [
    # tanh(10) = 1 in float32, and tanh has no gradient left there: every mean stays at the edge,
    # and a Gaussian sample around 1 leaves the box half the time.
    (True, "clip", 10.0, 1.0, 0.5),
    # A linear mean at 0 (zero kernel and bias) with std 0.5: P(|a| > 1) = 2 (1 - Phi(2)) = 0.0455.
    (False, "clip", 0.0, 0.0, 0.0455),
    # Squashed: the box mean is tanh(3) = 0.995 (saturated), and a sample u ~ N(3, 0.501) lands within 1%
    # of the edge when |u| >= atanh(0.99) = 2.647: P = Phi((3 - 2.647) / 0.501) = 0.759.
    (False, "tanh", 3.0, 1.0, 0.759),
])
def test_saturation_and_clipping_fractions_in_a_chunk(tanh_mean, squash, bias, saturated, clipped):
    config = VMPOConfig(**{**TINY, "tanh_mean": tanh_mean, "action_squash": squash, "iterations_per_chunk": 6})
    trainer = _trainer(config, num_envs=32)
    state = _with_head(trainer.init(jax.random.PRNGKey(0)), "mean", 0.0, bias)
    _, metrics = trainer.train_chunk(state)
    # 6 iterations x 8 steps x 32 envs x 2 dims = 3,072 sampled components: binomial std <= 0.01.
    assert float(metrics["policy/mean_saturated"]) == pytest.approx(saturated, abs=1e-6)
    assert float(metrics["policy/action_clipped"]) == pytest.approx(clipped, abs=0.04)


def test_policy_drift_over_a_chunk_is_zero_without_learning_and_positive_with_it():
    frozen = VMPOConfig(**TINY)
    object.__setattr__(frozen, "learning_rate", 0.0)  # the config rejects 0; Adam then leaves params as they are
    for config, moves in ((frozen, False), (VMPOConfig(**TINY), True)):
        trainer = _trainer(config)
        state = trainer.init(jax.random.PRNGKey(0))
        _, metrics = trainer.train_chunk(state)
        kl, shift = float(metrics["policy/kl_chunk"]), float(metrics["policy/mean_shift_chunk"])
        if moves:
            assert kl > 1e-6 and shift > 1e-4
        else:
            assert kl == 0.0 and shift == 0.0


def test_policy_drift_matches_the_closed_form_gaussian_kl():
    trainer = _trainer(VMPOConfig(**TINY))
    net, drift = trainer.internals["net"], trainer.internals["policy_drift"]
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, 7, 4))
    a = net.init(jax.random.PRNGKey(1), obs[0])
    b = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(2), x.shape), a)
    out = drift(a, b, obs)
    as_f64 = lambda params: [np.asarray(x, np.float64) for x in net.apply(params, obs, method=VMPONet.policy)]
    (m1, s1), (m2, s2) = as_f64(a), as_f64(b)
    kl = np.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5  # KL(a || b) per state and dim
    np.testing.assert_allclose(float(out["policy/kl_chunk"]), kl.sum(-1).mean(), rtol=1e-4)
    np.testing.assert_allclose(float(out["policy/mean_shift_chunk"]), np.sqrt(np.mean((m2 - m1) ** 2)), rtol=1e-4)
    assert float(drift(a, a, obs)["policy/kl_chunk"]) == 0.0


def test_categorical_policy_drift_and_metric_keys():
    trainer = _trainer(VMPOConfig(**TINY), "builtin:catch")
    state = trainer.init(jax.random.PRNGKey(0))
    _, metrics = trainer.train_chunk(state)
    assert float(metrics["policy/kl_chunk"]) > 0.0 and np.isfinite(float(metrics["value/explained_variance"]))
    for key in ("policy/mean_saturated", "policy/action_clipped", "policy/mean_shift_chunk"):
        assert key not in metrics  # Gaussian-only diagnostics


def test_explained_variance_known_answers():
    ev = _trainer(VMPOConfig(**TINY)).internals["explained_variance"]
    targets = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    assert float(ev(targets, targets)) == pytest.approx(1.0)
    assert float(ev(jnp.full_like(targets, 2.5), targets)) == pytest.approx(0.0)  # the targets' mean
    assert float(ev(targets + 7.0, targets)) == pytest.approx(1.0)  # a constant offset is not variance
    assert float(ev(2.0 * targets, targets)) == pytest.approx(0.0)  # error -G: as much variance as G
    # 1 - Var(G - V) / Var(G): G - V = [0.5, -0.5, 0.5, -0.5] -> 1 - 0.25 / 1.25.
    values = targets + jnp.array([[-0.5, 0.5], [-0.5, 0.5]])
    assert float(ev(values, targets)) == pytest.approx(0.8, rel=1e-5)


def test_new_fields_default_to_the_earlier_behaviour_for_saved_runs():
    from mpo_jax.configs import config_from_saved_dict, config_to_dict

    saved = config_to_dict(VMPOConfig(**TINY))
    for key in ("tanh_mean", "sampled_eval"):
        saved.pop(key)
    # Training as before (a tanh mean); the sampled evaluation is an extra evaluation only.
    assert config_from_saved_dict(VMPOConfig, saved) == VMPOConfig(**TINY, tanh_mean=True, sampled_eval=True)
