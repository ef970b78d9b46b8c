"""warpfinger: pneumatic soft-finger simulation in NVIDIA Warp and sensor placement for linear readouts."""

__version__ = "0.1.0"
