"""The MQES paper's Table 3, as data.

Source: "MQES: Max-Q Entropy Search", Table 3 ("Average return over 5 seeds with one standard
deviation at corresponding training step"), copied from /work/shared/paper/MQES-paper.txt and
checked against /work/shared/docs/protocol.md. The paper ran gym's v2 MuJoCo tasks (100-step
episodes); this project's gym_* tasks with gym_version = "v2" are those tasks, as far as
Gymnasium's files allow (docs/gym_tasks.md), and Brax's MJX tasks compare only loosely.

Keys are this project's task and algorithm names; values are (mean, std) over 5 seeds.
"""

from __future__ import annotations

SOURCE = "MQES paper, Table 3 (gym v2 MuJoCo tasks, 5 seeds, mean +- std, 100-step episodes)"
LABEL = "paper (gym v2)"
"""How the paper's numbers are labelled wherever they stand beside ours."""

PAPER_ALGOS = ("sac", "dsac", "mqes_g", "mqes_q")
PAPER_SEEDS = 5

# task -> (paper's name, budget in env steps, {algo: (mean, std)}); rows in the paper's order.
TABLE3: dict[str, tuple[str, int, dict[str, tuple[float, float]]]] = {
    "walker2d": ("Walker-v2", 125_000,
                 {"sac": (164.4, 20.7), "dsac": (204.2, 15.3), "mqes_g": (226.6, 18.7), "mqes_q": (212.1, 18.7)}),
    "ant": ("Ant-v2", 250_000,
            {"sac": (276.0, 24.5), "dsac": (456.5, 52.2), "mqes_g": (507.5, 12.2), "mqes_q": (456.5, 48.4)}),
    "humanoid": ("Humanoid-v2", 300_000,
                 {"sac": (487.5, 6.0), "dsac": (597.7, 4.4), "mqes_g": (612.3, 10.5), "mqes_q": (607.3, 13.6)}),
    "sparse_walker2d": ("Sparse Walker2d-v2", 125_000,
                        {"sac": (35.6, 8.8), "dsac": (38.8, 4.9), "mqes_g": (50.6, 3.1), "mqes_q": (47.9, 3.7)}),
    "sparse_ant": ("Sparse Ant-v2", 250_000,
                   {"sac": (47.2, 6.0), "dsac": (60.3, 8.4), "mqes_g": (66.4, 7.4), "mqes_q": (69.3, 15.3)}),
    "sparse_humanoidstandup": ("Sparse HumanoidStandup", 25_000,
                               {"sac": (5.3, 10.2), "dsac": (82.2, 17.9), "mqes_g": (95.0, 0.8),
                                "mqes_q": (94.9, 1.4)}),
    "pusher": ("Pusher-v2", 250_000,
               {"sac": (-55.7, 26.9), "dsac": (-21.1, 0.6), "mqes_g": (-21.0, 0.6), "mqes_q": (-20.8, 0.3)}),
    "hopper": ("Hopper-v2", 125_000,
               {"sac": (203.3, 19.9), "dsac": (248.9, 4.6), "mqes_g": (233.6, 7.6), "mqes_q": (234.2, 11.6)}),
    "sparse_hopper": ("Sparse Hopper-v2", 125_000,
                      {"sac": (25.3, 2.5), "dsac": (23.7, 2.9), "mqes_g": (23.3, 4.0), "mqes_q": (26.4, 2.3)}),
    "sparse_halfcheetah": ("Sparse HalfCheetah-v2", 125_000,
                           {"sac": (53.5, 12.7), "dsac": (70.2, 1.1), "mqes_g": (70.3, 0.5), "mqes_q": (68.3, 2.4)}),
    "sparse_humanoid": ("Sparse Humanoid-v2", 300_000,
                        {"sac": (24.9, 3.1), "dsac": (46.6, 8.6), "mqes_g": (60.4, 6.0), "mqes_q": (51.0, 10.3)}),
}

PAPER_TASKS = tuple(TABLE3)


def base_task(task: str) -> str:
  """``"hopper [physics_ls_iterations=4]"`` (a run with changed physics, as the report names it) -> ``"hopper"``;
  Gymnasium's version of a task, ``"gym_sparse_hopper [physics=mujoco]"``, -> ``"sparse_hopper"`` (the paper's
  tasks are gym's)."""
  name = task.split(" [", 1)[0]
  return name.removeprefix("gym_")


def paper_value(task: str, algo: str) -> tuple[float, float] | None:
  """(mean, std) of the paper's Table 3 for this task and algorithm, or None if it has none."""
  row = TABLE3.get(base_task(task))
  return None if row is None else row[2].get(algo)


def paper_budget(task: str) -> int | None:
  """The paper's training budget (env steps) for the task, or None."""
  row = TABLE3.get(base_task(task))
  return None if row is None else row[1]


def paper_task_name(task: str) -> str | None:
  row = TABLE3.get(base_task(task))
  return None if row is None else row[0]
