"""Warp device code (``@wp.kernel`` and ``@wp.func`` only), shipped as ``warpfinger.kernels``."""
