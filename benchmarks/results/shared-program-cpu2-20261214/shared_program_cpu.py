"""Algorithms as members of one program (chosen by a traced index) against runs of their own, on
ant, 1 seed each, 1000 steps (300 warm-up), evaluation every epoch. Prints compile and run times.
Run from the repository root: ``JAX_COMPILATION_CACHE_DIR= python benchmarks/results/shared-program-cpu2-20261214/shared_program_cpu.py [NAME ...]``
(NAMES: merged3 = dsac+mqes_g+mqes_q, merged4 = sac+dsac+mqes_g+mqes_q, mqes_g, sac; sparse4 =
merged4 on sparse_ant; paired4 = merged4 on ant and sparse_ant as one program, 8 members; default all).
"""
import dataclasses
import sys

from mqes_jax.config import TrainConfig
from mqes_jax.runner import train_run

ALGOS = [{"algo": a} for a in ("sac", "dsac", "mqes_g", "mqes_q")]
RUNS = {  # name: (task, algo, grid)
    "merged3": ("ant", "dsac", [{"algo": "dsac"}, {"algo": "mqes_g"}, {"algo": "mqes_q"}]),
    "merged4": ("ant", "sac", ALGOS),
    "mqes_g": ("ant", "mqes_g", None),
    "sac": ("ant", "sac", None),
    "sparse4": ("sparse_ant", "sac", ALGOS),
    "paired4": ("ant", "sac", [{"task": t, **a} for t in ("ant", "sparse_ant") for a in ALGOS]),
}
cfg = TrainConfig(task="ant", algo="dsac", steps=1000, warmup_steps=300, seeds=1, epochs_per_chunk=1)
for name in sys.argv[1:] or RUNS:
  task, algo, grid = RUNS[name]
  r = train_run(dataclasses.replace(cfg, task=task, algo=algo), f"/tmp/mb/{name}", progress=False, resume=False,
                grid=grid, checkpoint_every_s=None, log=lambda m: None)
  s = r.summary
  print(name, "members", len(s["final_eval_return"]), "compile_s", s["compile_s"], "run_s", s["run_s"],
        "env_steps/s", s["env_steps_per_s"], flush=True)
