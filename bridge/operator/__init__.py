"""The operator's side: the command schema, the command server and its client, `microswarm ctl`,
and the terminal dashboard."""
