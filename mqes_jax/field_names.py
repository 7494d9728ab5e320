"""Config field names shared by the trainer and the report, in a module with no JAX import."""

PHYSICS_FIELDS = ("physics_iterations", "physics_ls_iterations")
"""TrainConfig fields that change the task's physics (None: the task's own)."""
