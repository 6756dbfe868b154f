"""What a flight log shows without a model: measured step response, noise spectra, filter delay.

Modules: :mod:`~quadtune.analysis.step_response` (Wiener deconvolution of setpoint -> gyro over
windows, step metrics), :mod:`~quadtune.analysis.noise` (gyro and D-term spectra, over throttle),
:mod:`~quadtune.analysis.filters` (low-pass stages' response and delay), ``defaults``.
"""
