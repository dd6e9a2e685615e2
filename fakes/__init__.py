"""Emulated devices: a 3DM-GX1 IMU and EPOS 24/5 drives speaking their wire protocols over
pseudo-terminals, driven by a plant whose dynamics are handed in by the caller."""
