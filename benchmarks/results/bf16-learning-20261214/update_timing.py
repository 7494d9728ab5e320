import time

import jax

from mqes_jax.config import TrainConfig
from mqes_jax.train import make_trainer

for dt in ["float32", "bfloat16"]:
  for algo in ["sac", "dsac"]:
    cfg = TrainConfig(task="ant", algo=algo, steps=100000, buffer_capacity=1000, matmul_dtype=dt)
    tr = make_trainer(cfg)
    s = jax.jit(tr.init)(jax.random.key(0))
    batch = jax.tree.map(lambda x: jax.random.normal(jax.random.key(1), (256,) + x.shape, x.dtype), tr.transition_spec)
    up = jax.jit(tr.update, donate_argnums=0)
    s, m = up(s, batch, jax.random.key(2)); jax.block_until_ready(m)
    g = jax.grad(lambda p: tr.networks.critic_apply(p, batch.obs, batch.action).sum())(s.critic_params)  # noqa: B023
    n = 100; t = time.perf_counter()
    for i in range(n):
      s, m = up(s, batch, jax.random.key(i))
    jax.block_until_ready(m)
    print(dt, algo, f"{(time.perf_counter()-t)/n*1e3:.2f} ms", {k: float(v) for k, v in m.items()}, jax.tree.leaves(g)[0].dtype, flush=True)
