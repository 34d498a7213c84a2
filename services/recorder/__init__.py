"""Demonstration recording: the recorder service, episode formats, replay and the paper's metrics."""
