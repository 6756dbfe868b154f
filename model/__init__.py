"""Symbolic CasADi model of an X- or +-configuration quadcopter and its flight controller.

Physics and numerics only (casadi, numpy). Import the parts from here::

    from model import load_vehicle, ClosedLoop, ModelOptions, Gains, FCConfig
"""

from .closed_loop import OUTPUT_NAMES, SETPOINT_NAMES, ClosedLoop, ModelOptions, Plant
from .controller import AXES, GAIN_NAMES, AxisGains, FCConfig, Gains
from .errors import ArgumentError, InputError, NumericalError, QuadtuneError, known_keywords
from .geometry import LAYOUTS, allocation_matrix, get_layout, mixer_matrix
from .inertia import Component, MassProperties, combine, paper_inertia
from .params import GRAVITY, PARAM_NAMES, PARAM_UNITS, PhysicalParams
from .vehicle import MotorSpec, Payload, Vehicle, as_vehicle, load_vehicle, vehicle_from_dict

__all__ = [
    "AXES", "AxisGains", "ClosedLoop", "Component", "FCConfig", "GAIN_NAMES", "GRAVITY", "Gains",
    "InputError", "LAYOUTS", "MassProperties", "ModelOptions", "MotorSpec", "NumericalError",
    "OUTPUT_NAMES", "PARAM_NAMES", "PARAM_UNITS", "Payload", "PhysicalParams", "Plant",
    "QuadtuneError", "SETPOINT_NAMES", "Vehicle", "allocation_matrix", "ArgumentError",
    "as_vehicle", "combine", "get_layout", "known_keywords", "load_vehicle",
    "mixer_matrix", "paper_inertia", "vehicle_from_dict",
]
