"""The live daemon: the supervisor, the worker processes that host groups, the group nodes
(poses in, 100 Hz control, setpoints out), the radio hopper and the `fly` command."""
