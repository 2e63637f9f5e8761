"""prefdist: deep reinforcement learning from human preferences, on a laptop or a Ray cluster."""

__version__ = "0.1.0"
