"""procedures: what the station does, in order, as plain functions of a context."""
