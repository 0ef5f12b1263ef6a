"""Flight logs (DESIGN.md "Flight logs"): the writer the daemon feeds, the vectorised reader,
and what reads them back offline: report, replay."""
