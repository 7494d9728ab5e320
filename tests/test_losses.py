import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax import losses


def _brute_force_quantile_huber(pred, target, taus, kappa):
  total = 0.0
  for i in range(len(pred)):
    acc = 0.0
    for j in range(len(target)):
      u = target[j] - pred[i]
      h = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
      acc += abs(taus[i] - (1.0 if u < 0 else 0.0)) * h / kappa
    total += acc / len(target)
  return total


def test_quantile_huber_matches_double_loop():
  rng = np.random.default_rng(0)
  for kappa in (1.0, 0.5, 3.0):
    pred = rng.normal(size=7).astype(np.float32) * 2
    target = rng.normal(size=5).astype(np.float32) * 2
    taus = (2 * np.arange(7) + 1) / 14
    got = losses.quantile_huber_loss(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(taus, jnp.float32), kappa)
    np.testing.assert_allclose(got, _brute_force_quantile_huber(pred, target, taus, kappa), rtol=1e-5)


def test_quantile_loss_minimised_at_true_quantiles():
  # For a fixed target sample set, the gradient of the loss w.r.t. pred_i vanishes (in the
  # Huber-smoothed sense, kappa small) at the tau_i-quantile of the targets.
  target = jnp.linspace(0.0, 1.0, 1001)
  taus = jnp.asarray([0.1, 0.5, 0.9])
  grad = jax.grad(losses.quantile_huber_loss)(jnp.asarray([0.1, 0.5, 0.9]), target, taus, 1e-3)
  np.testing.assert_allclose(grad, 0.0, atol=2e-3)


def test_soft_target_min_per_quantile_and_terminal():
  next_values = jnp.asarray([[1.0, 5.0, 2.0], [3.0, 4.0, 0.0]])
  got = losses.soft_target(next_values, next_log_prob=jnp.asarray(-1.0), reward=jnp.asarray(0.5),
                           terminated=jnp.asarray(0.0), gamma=0.9, alpha=0.2)
  np.testing.assert_allclose(got, 0.5 + 0.9 * (np.array([1.0, 4.0, 0.0]) + 0.2), rtol=1e-6)
  got_terminal = losses.soft_target(next_values, jnp.asarray(-1.0), jnp.asarray(0.5), jnp.asarray(1.0), 0.9, 0.2)
  np.testing.assert_allclose(got_terminal, [0.5, 0.5, 0.5])


def test_scalar_critic_loss_and_actor_loss():
  values = jnp.asarray([[2.0], [4.0]])
  np.testing.assert_allclose(losses.scalar_critic_loss(values, jnp.asarray([3.0])), 0.5 * (1 + 1))
  q = jnp.asarray([[1.0, 3.0], [0.0, 1.0]])  # means 2.0 and 0.5 -> min 0.5
  np.testing.assert_allclose(losses.actor_loss(q, jnp.asarray(-2.0), 0.1), 0.1 * -2.0 - 0.5)


def test_quantile_critic_loss_sums_two_critics():
  rng = np.random.default_rng(1)
  values = rng.normal(size=(2, 4)).astype(np.float32)
  target = rng.normal(size=4).astype(np.float32)
  taus = (2 * np.arange(4) + 1) / 8
  expected = sum(_brute_force_quantile_huber(values[k], target, taus, 1.0) for k in range(2))
  np.testing.assert_allclose(losses.quantile_critic_loss(jnp.asarray(values), jnp.asarray(target), 1.0),
                             expected, rtol=1e-5)


def test_temperature_gradient_sign():
  # Entropy below target (log_prob high) -> gradient pushes log_alpha up.
  g = jax.grad(lambda la: losses.temperature_loss(la, jnp.asarray(5.0), -1.0))(jnp.asarray(0.0))
  assert g < 0
