"""quadtune: tune quadcopter flight-controller PID gains from stand recordings and flight logs.

``tuner`` reads data, builds problems from the symbolic model in :mod:`model`, solves them and
writes reports. The recording format lives in :mod:`quadtune.data.recording`, the importers of real logs
in :mod:`quadtune.data.importers`.
"""

__version__ = "0.1.0"
