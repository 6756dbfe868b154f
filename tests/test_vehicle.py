"""Vehicle files, inertia from components, payload change."""

import numpy as np
import pytest

from quadtune.model import InputError, Payload, load_vehicle, vehicle_from_dict
from quadtune.model.inertia import Component, combine, paper_inertia, steiner

from conftest import PAPER_X


def test_paper_table5_reproduced(paper_vehicle):
    inertia = paper_vehicle.inertia
    # Table 5 to 6 significant digits (NOTES.md: 0.0528311594, 0.0981417022)
    assert f"{inertia[0, 0]:.6g}" == "0.0528312"
    assert f"{inertia[1, 1]:.6g}" == "0.0528312"
    assert f"{inertia[2, 2]:.6g}" == "0.0981417"
    assert np.isclose(inertia[0, 0], 0.0528311594, rtol=0, atol=1e-10)
    assert np.isclose(inertia[2, 2], 0.0981417022, rtol=0, atol=1e-10)
    assert np.count_nonzero(inertia - np.diag(np.diag(inertia))) == 0
    assert paper_vehicle.mass == pytest.approx(1.325)


def test_paper_formula_by_hand():
    m, mt, d, a, b, c = 0.472, 0.853, 0.2265, 0.095, 0.095, 0.115
    i = paper_inertia(m, mt, d, a, b, c)
    assert i[0, 0] == pytest.approx(2 * m * d**2 + mt * (c**2 + b**2) / 12 + mt * (c / 2) ** 2)
    assert i[2, 2] == pytest.approx(mt * (a**2 + b**2) / 12 + 4 * m * d**2)


def _vehicle_dict(**inertia):
    import tomllib

    data = tomllib.loads(PAPER_X.read_text())
    data["inertia"] = inertia
    return data


def test_components_model_is_physical():
    v = vehicle_from_dict(_vehicle_dict(model="components"))
    d, l_in = 0.2265, 0.0665
    m_motor, m_arm, m_body = 0.316, 0.156, 0.853
    # point motors on the diagonals: Ixx = m d^2 / 2, Izz = m d^2; rods from l to l+L likewise
    rod_r2 = (d**3 - l_in**3) / (3 * (d - l_in))  # mean of r^2 along a uniform rod
    ixx = m_motor * d**2 / 2 + m_arm * rod_r2 / 2 + m_body * (0.095**2 + 0.115**2) / 12
    izz = m_motor * d**2 + m_arm * rod_r2 + m_body * (0.095**2 + 0.095**2) / 12
    assert v.inertia[0, 0] == pytest.approx(ixx, rel=1e-12)
    assert v.inertia[1, 1] == pytest.approx(ixx, rel=1e-12)
    assert v.inertia[2, 2] == pytest.approx(izz, rel=1e-12)
    # NOTES.md: a 1.3 kg quad of this size has I_xx around 0.01-0.02 kg m^2
    assert 0.01 < v.inertia[0, 0] < 0.02
    assert np.allclose(v.mass_properties.cg, 0)


def test_direct_inertia():
    v = vehicle_from_dict(_vehicle_dict(model="direct", ixx_kg_m2=0.015, iyy_kg_m2=0.016,
                                        izz_kg_m2=0.028, ixz_kg_m2=-0.001))
    assert v.inertia[0, 2] == v.inertia[2, 0] == -0.001
    assert v.inertia[1, 1] == 0.016
    assert v.mass == pytest.approx(1.325)


def test_steiner_point_mass_payload(paper_vehicle):
    base = paper_vehicle.mass_properties
    r = np.array([0.05, -0.02, 0.06])
    mp = paper_vehicle.mass_properties_with(Payload(0.1, tuple(r)))
    assert mp.mass == pytest.approx(1.425)
    assert np.allclose(mp.cg, 0.1 * r / 1.425)
    # about the new CG: base shifted by -cg, payload at r - cg
    expected = base.inertia + steiner(base.mass, -mp.cg) + steiner(0.1, r - mp.cg)
    assert np.allclose(mp.inertia, expected, rtol=0, atol=1e-15)
    # equivalently (reduced mass): I = I0 + m M/(m+M) (|r|^2 1 - r r^T)
    mu = 0.1 * base.mass / (0.1 + base.mass)
    assert np.allclose(mp.inertia, base.inertia + steiner(mu, r), atol=1e-15)


def test_payload_below_centre_raises_roll_inertia_and_moves_rotors(paper_vehicle):
    p0 = paper_vehicle.physical_params()
    p1 = paper_vehicle.physical_params(Payload(0.1, (0.0, 0.0, 0.08)))
    assert p1.mass == pytest.approx(p0.mass + 0.1)
    assert p1.inertia[0, 0] > p0.inertia[0, 0] and p1.inertia[1, 1] > p0.inertia[1, 1]
    assert p1.inertia[2, 2] == pytest.approx(p0.inertia[2, 2])
    # a forward payload moves the CG forward: the rotors move aft relative to it
    p2 = paper_vehicle.physical_params(Payload(0.1, (0.05, 0.0, 0.0)))
    assert np.all(p2.rotor_xy[:, 0] < p0.rotor_xy[:, 0])
    hover = p2.hover_thrust()
    assert hover.sum() == pytest.approx(p2.mass * p2.g)
    # front motors (3, 4 in the paper's numbering) carry more
    assert hover[2] > hover[0] and hover[3] > hover[1]


def test_cuboid_component():
    c = Component("box", 2.0, (0, 0, 0), "cuboid", (0.1, 0.2, 0.3))
    mp = combine([c])
    assert np.allclose(np.diag(mp.inertia), 2.0 / 12 * np.array([0.13, 0.10, 0.05]))


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["motor"].pop("thrust_max_n"), "motor.thrust_max_n"),
    (lambda d: d["motor"].__setitem__("time_constant_s", -1), "motor.time_constant_s"),
    (lambda d: d["frame"].__setitem__("layout", "hexa"), "frame.layout"),
    (lambda d: d["masses"].__setitem__("battery", "heavy"), "masses.battery"),
    (lambda d: d["body"].__setitem__("size_m", [0.1, 0.1]), "body.size_m"),
    (lambda d: d["inertia"].__setitem__("model", "guess"), "inertia.model"),
    (lambda d: d["motor"].__setitem__("thrust_max_n", 3.0), "motor.thrust_max_n"),
    (lambda d: d.pop("frame"), "frame"),
])
def test_invalid_vehicle_names_field(tmp_path, mutate, field):
    import tomllib

    import tomli_w

    data = tomllib.loads(PAPER_X.read_text())
    mutate(data)
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(InputError) as err:
        load_vehicle(path)
    assert err.value.field == field
    assert "bad.toml" in str(err.value) and field in str(err.value)


def test_not_toml(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text("name = [unclosed\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_vehicle(path)
    with pytest.raises(InputError, match="cannot read"):
        load_vehicle(tmp_path / "missing.toml")


def test_params_vector_round_trip(paper_vehicle):
    from quadtune.model import PARAM_NAMES, PhysicalParams

    p = paper_vehicle.physical_params(Payload(0.1, (0.02, 0.01, 0.05)))
    v = p.to_vector()
    assert v.shape == (len(PARAM_NAMES),)
    q = PhysicalParams.from_vector(v)
    assert np.array_equal(q.to_vector(), v)
    assert q.with_values(ixx=0.02).inertia[0, 0] == 0.02
    with pytest.raises(InputError, match="unknown physical parameter"):
        p.with_values(inertia_xx=1)
    with pytest.raises(InputError, match="mass"):
        p.with_values(mass=-1)
