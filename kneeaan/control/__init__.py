"""The control side: per-tick law, safety supervisor, real-time process."""
