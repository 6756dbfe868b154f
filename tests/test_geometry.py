"""Allocation and mixer from rotor positions and spin directions."""

import numpy as np
import pytest

from quadtune.model import LAYOUTS, InputError, allocation_matrix, get_layout, mixer_matrix
from quadtune.model.geometry import rotor_positions

ARM, CM = 0.2265, 0.016


def _alloc(name):
    layout = get_layout(name)
    return allocation_matrix(rotor_positions(layout, ARM), layout.spins, CM)


def test_paper_preset_gives_eq13_exactly():
    l = ARM * np.sqrt(0.5)  # moment arm of a rotor on the diagonal
    eq13 = {  # paper eq. (13), rows psi, theta, phi
        "yaw": [-CM, CM, -CM, CM],
        "pitch": [-l, -l, l, l],
        "roll": [-l, l, l, -l],
    }
    a = _alloc("paper")
    assert np.array_equal(a[0], [1, 1, 1, 1])
    assert np.array_equal(a[1], eq13["roll"])
    assert np.array_equal(a[2], eq13["pitch"])
    assert np.array_equal(a[3], eq13["yaw"])


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_mixer_inverts_allocation(name):
    a = _alloc(name)
    m = mixer_matrix(a)
    assert np.allclose(m @ a, np.eye(4), atol=1e-12)
    # diagonal pairs (X) / opposite motors (+) share a spin direction; spins sum to zero
    assert sum(LAYOUTS[name].spins) == 0


def test_table1_roll_rows_match_eq13():
    a = _alloc("paper")
    hover = np.full(4, 3.0)
    up, down = 0.2, -0.2
    left = hover + np.array([up, down, down, up])  # "flight to left": M1, M4 risen, M2, M3 lowered
    right = hover + np.array([down, up, up, down])
    assert (a @ left)[1] < 0 and (a @ right)[1] > 0  # negative roll = roll to the left
    assert np.allclose((a @ left)[[2, 3]], 0) and np.allclose((a @ right)[[2, 3]], 0)


def test_table1_pitch_rows_are_mislabelled():
    """NOTES.md: 'forward flight' (M1, M3 lowered, M2, M4 risen) is a yaw pattern in eq. (13)."""
    a = _alloc("paper")
    w = a @ (np.full(4, 3.0) + np.array([-0.2, 0.2, -0.2, 0.2]))
    assert np.allclose(w[1:3], 0) and w[3] > 0
    w = a @ (np.full(4, 3.0) + np.array([0.2, 0.2, -0.2, -0.2]))  # "rotation left" row
    assert np.allclose(w[[1, 3]], 0) and w[2] < 0  # pitch (nose down), not yaw


def test_px4_quad_x_mixer_signs():
    # PX4 quad_x: rotor 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW;
    # its mixer's (roll, pitch, yaw) signs per motor are (-,+,+), (+,-,+), (+,+,-), (-,-,-)
    m = mixer_matrix(_alloc("px4_quad_x"))
    expected = np.array([[-1, 1, 1], [1, -1, 1], [1, 1, -1], [-1, -1, -1]])
    assert np.array_equal(np.sign(m[:, 1:]), expected)
    assert np.allclose(m[:, 0], 0.25)


def test_betaflight_quad_x_positions_and_roll():
    layout = get_layout("betaflight_quad_x")
    pos = rotor_positions(layout, ARM)
    # motor 1 rear-right, 2 front-right, 3 rear-left, 4 front-left
    assert np.array_equal(np.sign(pos[:, :2]), [[-1, 1], [1, 1], [-1, -1], [1, -1]])
    m = mixer_matrix(_alloc("betaflight_quad_x"))
    # Betaflight mixerQuadX roll column: -1, -1, +1, +1 (positive roll lowers the right side)
    assert np.array_equal(np.sign(m[:, 1]), [-1, -1, 1, 1])


def test_plus_configuration_from_table2():
    """Table 2 '+' column with the sign convention that turns its X column into eq. (13)."""
    a = _alloc("plus")
    m = mixer_matrix(a)
    # M1 = T - theta + psi, M2 = T + phi - psi, M3 = T + theta + psi, M4 = T - phi - psi
    signs = np.array([[0, -1, 1], [1, 0, -1], [0, 1, 1], [-1, 0, -1]])
    assert np.array_equal(np.sign(np.round(m[:, 1:], 12)), signs)
    assert np.allclose(np.abs(a[1:3]).max(), ARM)  # '+' moment arm is the full arm length


def test_x_table2_is_eq13_with_pitch_and_roll_flipped():
    m = mixer_matrix(_alloc("paper"))
    table2 = np.array([[1, 1, -1], [1, -1, 1], [-1, -1, -1], [-1, 1, 1]])  # theta, phi, psi
    ours = np.sign(m[:, [2, 1, 3]])  # pitch, roll, yaw
    assert np.array_equal(ours[:, :2], -table2[:, :2])
    assert np.array_equal(ours[:, 2], table2[:, 2])


def test_unknown_layout():
    with pytest.raises(InputError, match="unknown layout 'hexa'"):
        get_layout("hexa")
