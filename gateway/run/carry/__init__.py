"""A cooperative carry on the cell: the runner, the lockstep engine, resuming, the run's
figures and its plot."""
