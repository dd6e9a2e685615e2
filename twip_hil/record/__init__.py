"""Logs: the MCAP recorder and its schemas, reading a log back, and what is made from it:
the replay summary, verification, recovery of a damaged log."""
