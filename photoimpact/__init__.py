"""photoimpact: high-speed photoelastic video of granular impacts into physics."""

__version__ = "0.1.0"
