"""The host side of the robot: configuration, the serial drivers, the fixed-rate loop with
its safety stops, and ``run``, which puts them together on real or emulated ports."""
