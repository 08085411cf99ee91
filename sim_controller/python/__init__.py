"""The Python reference model of the V+ programs (program.py) behind a TCP server
(server.py): the same protocol, written apart from the interpreter in vplus/, which
imports nothing from here (tests/test_layers.py checks it)."""
