"""A shared-workspace run on the cell: the runner, the supervisor that grants motion,
resuming from where each robot stands, and the approach to a task's start."""
