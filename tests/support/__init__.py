"""Helpers shared by the test files (python-can's ``test/`` keeps its helpers the same way):
``support.flight``, a flight behind the command server's seam; ``support.server``, the
command server on a real Unix socket and raw clients of it; ``support.plans``, plan files; ``support.udp``, local UDP sockets; ``support.nodes``, a group
node on the emulated air."""
