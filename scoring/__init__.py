"""Metrics as pure functions of arrays: what every scorer of the project shares."""
