"""A carry's geometry: the move file, the planner, the strain model, the linked jog's moves."""
