"""Where a sparse threshold's tail comes from: per untrained policy and per episode step.

  python benchmarks/sparse_threshold_by_policy.py     (HumanoidStandup, the recorded calibration's sample)
"""
import jax, numpy as np, json
from mqes_jax.envs import calibration
rec = calibration.calibrate("humanoidstandup", episodes=500, seed=0, policies=100, return_samples=True)
s = rec.pop("samples"); thr = 1.49682
print(json.dumps({k: rec[k] for k in ("threshold", "fraction_at_or_above", "sample_max", "seconds")}))
q = s.reshape(100, 100, 5)  # [policy, t, episode slot]
above = q >= thr
per_policy = above.sum(axis=(1, 2)); per_t = above.sum(axis=(0, 2))
print("policies with any:", int((per_policy > 0).sum()), "counts:", sorted(per_policy[per_policy > 0].tolist(), reverse=True)[:20])
print("per t (nonzero):", {int(t): int(c) for t, c in enumerate(per_t) if c})
print("quantiles of all:", np.quantile(s, [0.5, 0.9, 0.99, 0.999]).round(4).tolist())
print("quantile 0.999 excluding t=0:", float(np.quantile(q[:, 1:, :], 0.999)))
