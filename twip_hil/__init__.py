"""twip-hil: run the Raffo et al. (2015) nonlinear H-infinity controller against a
two-wheeled self-balancing robot's serial devices, real or emulated, and log every run to MCAP."""

__version__ = "0.1.0"
