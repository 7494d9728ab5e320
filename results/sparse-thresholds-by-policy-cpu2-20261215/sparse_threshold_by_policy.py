"""Where a sparse threshold's tail comes from: per untrained policy and per episode step.

  python results/sparse-thresholds-by-policy-cpu2-20261215/sparse_threshold_by_policy.py [TASK]    (default humanoidstandup)

Re-runs the recorded calibration (its episodes, policies and seed, from sparse_thresholds.json) and
splits the sample at the threshold it finds by policy and by step of the episode.
"""
import json
import sys

import numpy as np

from mqes_jax.envs import calibration, sparse

base = sparse.base_name(sys.argv[1] if len(sys.argv) > 1 else "humanoidstandup")
recorded = sparse.load_thresholds()[base]
rec = calibration.calibrate(base, recorded["episodes"], recorded["seed"], recorded["policies"],
                            recorded["episode_length"], return_samples=True)
samples, threshold = rec.pop("samples"), rec["threshold"]
print(json.dumps({k: rec[k] for k in ("threshold", "fraction_at_or_above", "sample_max", "seconds")}))
# calibration's sample is laid out [policy, step, episode slot] (make_sampler's reshape(-1))
per_policy_slots = rec["episodes"] // rec["policies"]
above = samples.reshape(rec["policies"], rec["episode_length"], per_policy_slots) >= threshold
per_policy, per_step = above.sum(axis=(1, 2)), above.sum(axis=(0, 2))
print("policies with any:", int((per_policy > 0).sum()), "of", rec["policies"],
      "counts:", sorted(per_policy[per_policy > 0].tolist(), reverse=True))
print("per step (nonzero):", {int(t): int(c) for t, c in enumerate(per_step) if c})
print("quantiles 0.5, 0.9, 0.99, 0.999:", np.quantile(samples, [0.5, 0.9, 0.99, 0.999]).round(4).tolist())
