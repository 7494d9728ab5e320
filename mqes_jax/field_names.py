"""Config field names shared by the trainer and the report, in a module with no JAX import."""

PHYSICS_FIELDS = ("physics_iterations", "physics_ls_iterations")
"""TrainConfig fields that change the task's physics (None: the task's own)."""

SCHEDULING_FIELDS = ("overlap_evaluation", "overlap_physics", "physics_threads")
"""TrainConfig fields that change only when and on how many host threads the work is done, never a
number of the run: the report merges runs that differ only in these."""

RESUMABLE_SCHEDULING_FIELDS = ("overlap_physics", "physics_threads")
"""Of those, the ones a run may resume with at other values: they leave the state a checkpoint
holds as it is (``overlap_evaluation`` does not: a checkpoint then holds an evaluation in flight)."""
