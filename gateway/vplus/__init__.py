"""The V+ programs as files: `cellsync vplus check` and `cellsync vplus export`.

The checker and the parser live with the interpreter (sim_controller/vplus/); this room is
the gateway's one door to them besides the simulated cell (gateway.simcell)."""
