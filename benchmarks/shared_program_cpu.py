"""One program for dsac + mqes_g + mqes_q (members chosen by a traced index) against mqes_g alone,
on ant, 1 seed each, 1000 steps (300 warm-up), evaluation every epoch. Prints compile and run
times. Run from the repository root: ``JAX_COMPILATION_CACHE_DIR= python benchmarks/shared_program_cpu.py``.
"""
import dataclasses

from mqes_jax.config import TrainConfig
from mqes_jax.runner import train_run
cfg = TrainConfig(task="ant", algo="dsac", steps=1000, warmup_steps=300, seeds=1, epochs_per_chunk=1)
for name, algo, grid in [("merged", "dsac", [{"algo": "dsac"}, {"algo": "mqes_g"}, {"algo": "mqes_q"}]),
                         ("mqes_g", "mqes_g", None)]:
  r = train_run(dataclasses.replace(cfg, algo=algo), f"/tmp/mb/{name}", progress=False, resume=False, grid=grid,
                checkpoint_every_s=None, log=lambda m: None)
  s = r["summary"]
  print(name, "members", len(s["final_eval_return"]), "compile_s", s["compile_s"], "run_s", s["run_s"],
        "env_steps/s", s["env_steps_per_s"], flush=True)
