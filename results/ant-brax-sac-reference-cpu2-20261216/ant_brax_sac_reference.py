"""Does Brax's own SAC learn to run on our Ant? An outside reference for the Ant plateau.

  PYTHONPATH=. python results/ant-brax-sac-reference-cpu2-20261216/ant_brax_sac_reference.py OUT_CSV [STEPS] [SEED]     (repo root)

Our SAC (and DSAC, MQES) on ``ant`` (Brax's MJX Ant, 100-step episodes) levels off near 80 per
episode within 250k steps (``results/table3/README.md``), where the paper's gym Ant-v2 scores are
276-508. This trains ``brax.training.agents.sac`` (Brax's implementation, none of our code but the
environment's name) on the same environment, with the paper's settings where Brax has them (the
benchmark's Brax anchor's, ``benchmarks.bench.brax_sac_settings``), 10,000 warm-up steps (Brax
fills its replay with the untrained policy's actions) and an evaluation every 10,000 steps. If it
also levels off near 80, the plateau belongs to the environment and the budget, not to our trainer; if it runs, ours has a bug.

Writes one CSV row per evaluation: env steps, mean evaluation return over Brax's evaluation
episodes, and seconds since start.
"""
import functools
import sys
import time

from benchmarks.bench import BRAX_SAC_HIDDEN_SIZES, brax_sac_settings, install_brax_shim
from mqes_jax.atomic_files import atomic_write_text
from mqes_jax.envs.tasks import brax_env, quiet_brax_import


def main(argv: list[str]) -> int:
  if not 1 <= len(argv) <= 3:
    print(__doc__, file=sys.stderr)
    return 2
  out = argv[0]
  steps = int(argv[1]) if len(argv) > 1 else 250_000
  seed = int(argv[2]) if len(argv) > 2 else 0
  if steps < 20_000:
    raise ValueError(f"STEPS must be at least 20000 (10,000 of warm-up and some learning), got {steps}")
  install_brax_shim()  # Brax 0.14.2's trainer calls jax.device_put_replicated, gone from JAX
  with quiet_brax_import():
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

  env = brax_env("ant")
  rows: list[tuple[int, float, float]] = []
  start = time.time()

  def progress(num_steps, metrics):
    rows.append((int(num_steps), float(metrics["eval/episode_reward"]), round(time.time() - start, 1)))
    text = "env_steps,eval_return,seconds\n" + "".join(f"{s},{r:.3f},{t}\n" for s, r, t in rows)
    atomic_write_text(out, text)  # rewritten whole each time, so an interrupted run keeps its rows
    print(f"{num_steps} steps: eval return {rows[-1][1]:.1f} ({rows[-1][2]:.0f} s)", flush=True)

  sac_train.train(
      environment=env,
      network_factory=functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=BRAX_SAC_HIDDEN_SIZES),
      progress_fn=progress,
      **brax_sac_settings(steps, num_evals=steps // 10_000 + 1, min_replay_size=10_000, max_replay_size=steps,
                          seed=seed),
  )
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
