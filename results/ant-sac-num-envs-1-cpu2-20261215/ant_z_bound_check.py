"""Does Ant learn to run once a high torso no longer ends the episode? A diagnostic, not a paper task.

  python results/ant-sac-num-envs-1-cpu2-20261215/ant_z_bound_check.py [mqes-jax train flags...]

Registers, for this process only, ``ant_no_upper_z``: our ``ant`` (Brax's MJX Ant) with its healthy
range's upper bound raised from 1.0 to 100 (episodes still end when the torso drops below 0.2), then
runs ``mqes-jax train --task ant_no_upper_z`` with the flags given. Compare its eval_return with an
``ant`` run of the same flags: random motion throws this Ant's torso above 1.0 within about 25
steps (``ant_early_termination.py``), so if that is what keeps the learned policies still, this
variant learns to run where ``ant`` does not.
"""
import sys

from mqes_jax import cli
from mqes_jax.envs import tasks

tasks.register_task("ant_no_upper_z", lambda: tasks.brax_env("ant", healthy_z_range=(0.2, 100.0)),
                    "Ant (MJX) ending only when the torso drops below 0.2 (diagnostic)")
sys.exit(cli.main(["train", "--task", "ant_no_upper_z", *sys.argv[1:]]))
