"""Named defaults of the firmware room."""

__all__ = ["DEFAULT_FIRMWARES", "BETAFLIGHT_PROFILE"]

DEFAULT_FIRMWARES = ("px4@1.16", "betaflight@4.5", "ardupilot@4.5")
"""Written when the caller names no version: PX4 1.16 so that the file turns the yaw torque
low-pass (MC_YAW_TQ_CUTOFF, 2 Hz by default) off where it exists (QGroundControl skips a name a
firmware lacks); Betaflight 4.5 and ArduPilot 4.5, the stable releases the stored sources match."""

BETAFLIGHT_PROFILE = 0
"""PID profile the Betaflight CLI file selects (``profile 0``), the one boards boot with."""
