"""The GNSS replayer process (VVE replay): a recorded trace plays the real car's RTK receiver."""
