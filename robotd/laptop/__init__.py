"""The engineer's laptop: live view, plots, MCAP export and the client that asks a robot to record."""
