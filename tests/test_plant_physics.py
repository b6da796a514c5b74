"""The simulated rig against physics: bounds, rest, polytropic compression, tracking."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from plant import dynamics
from plant.chattering import measure
from plant.params import ControllerParams, RigParams, SensorParams
from plant.sensor import Sensor
from plant.simulation import PlantSimulation, rest_pressure
from plant.sources import ReferenceSource, SimulatedRig


def _integrate(params: RigParams, state: np.ndarray, u: float, seconds: float, dt=1e-4):
    P = dynamics.pack_rig(params)
    s = state.astype(float).copy()
    scratch = [np.empty(5) for _ in range(5)]
    for i in range(round(seconds / dt)):
        dynamics.rk4_step(s, u, i * dt, dt, P, *scratch)
    return s


@pytest.mark.parametrize(("f", "h"), [(0.5, 1e-3), (1.0, 1e-3), (0.5, 5e-3)])
def test_pressures_stay_between_exhaust_and_supply(f, h):
    sim = PlantSimulation(h=h, f=f)
    lo, hi = np.inf, -np.inf
    for _ in range(round(10 / h) // 500):
        sim.advance(500)
        lo = min(lo, sim.state[:, 2:4].min())
        hi = max(hi, sim.state[:, 2:4].max())
    assert sim.rig.p_exhaust <= lo and hi <= sim.rig.p_supply
    assert hi - lo > 1e5  # the valves really work the chambers


def test_closed_valves_equal_pressures_no_load_stays_at_rest():
    p = dataclasses.replace(RigParams(), leak_fraction=0.0, F_load_amplitude=0.0)
    s0 = np.array([0.01, 0.0, 4e5, 4e5, 0.0])
    s = _integrate(p, s0, u=0.0, seconds=1.0)
    np.testing.assert_array_equal(s, s0)


def test_closed_chamber_follows_the_polytropic_law():
    # no flow, no friction, a huge mass coasting at 0.02 m/s: each chamber is a closed
    # volume compressed (or expanded) by a known displacement, p V^k = const.
    p = dataclasses.replace(
        RigParams(), leak_fraction=0.0, F_load_amplitude=0.0, b_v=0.0, F_coulomb=0.0, M=1e12
    )
    s0 = np.array([0.0, 0.02, 3e5, 5e5, 0.0])
    s = _integrate(p, s0, u=0.0, seconds=2.0)
    dy = s[0] - s0[0]
    assert dy == pytest.approx(0.04, rel=1e-6)
    v0 = p.V_dead + p.S * p.stroke / 2
    pp = s0[2] * (v0 / (v0 + p.S * dy)) ** p.k_poly
    pn = s0[3] * (v0 / (v0 - p.S * dy)) ** p.k_poly
    assert s[2] == pytest.approx(pp, rel=1e-9)
    assert s[3] == pytest.approx(pn, rel=1e-9)
    # isothermal hand figure for scale: the polytropic one compresses harder
    assert s[3] > s0[3] * v0 / (v0 - p.S * dy)


def test_rest_pressure_balances_the_leaks():
    p = RigParams()
    p0 = rest_pressure(p)
    assert p.p_exhaust < p0 < p.p_supply
    assert abs(dynamics.chamber_flow(p0, 0.0, dynamics.pack_rig(p))) < 1e-12


def test_valve_flow_is_choked_below_the_critical_ratio():
    p = RigParams()
    P = dynamics.pack_rig(p)
    cg = P[dynamics.I_C]
    q1 = dynamics.orifice_flow(7e5, 1e5, cg, p.b_critical)
    q2 = dynamics.orifice_flow(7e5, 2e5, cg, p.b_critical)
    assert q1 == pytest.approx(q2) == pytest.approx(cg * 7e5)
    # the rating: 700 L/min (ANR) at 7 -> 6 bar abs through the fully open valve
    q_rated = dynamics.orifice_flow(7e5, 6e5, cg, p.b_critical)
    # (ISO 6358 rates at 293.15 K; the air here is at T_air, hence the sqrt(T0/T) factor)
    expected = 700.0 * np.sqrt(293.15 / p.T_air)
    assert q_rated / 1.185 * 60e3 == pytest.approx(expected, rel=1e-9)
    assert dynamics.orifice_flow(3e5, 5e5, cg, p.b_critical) < 0


def _gain_trace(sim: PlantSimulation, seconds: float, every: int = 10):
    out = []
    for _ in range(round(seconds / sim.h) // every):
        sim.advance(every)
        out.append(sim.gain.copy())
    return np.arange(1, len(out) + 1) * every * sim.h, np.array(out)[:, 0]


def test_the_adaptive_gain_stays_in_bounds_rises_under_a_load_step_and_falls_back():
    rig = dataclasses.replace(RigParams(), F_load_step=400.0, t_load_step=10.0)
    sim = PlantSimulation(h=1e-3, f=0.1, rig=rig)
    t, K = _gain_trace(sim, 20.0)
    c = sim.controller
    assert c.law == "adaptive_twisting"  # the default, as in the study
    assert np.all((K >= c.K_min) & (K <= c.K_max))
    before = K[(t > 6) & (t <= 10)].max()
    after = K[(t > 10) & (t <= 11)].max()
    late = K[(t > 14) & (t <= 18)].mean()
    assert after > before + 1.0  # the payload needs more gain: it climbs
    assert late < before + 0.2  # and it comes back once the chambers have taken the load


@pytest.mark.parametrize("f", [round(0.1 * k, 1) for k in range(1, 11)])
def test_the_adaptive_controller_tracks_within_2_mm_over_the_protocol(f):
    assert measure(h=1e-3, f=f).rms_tracking_error < 2e-3


def test_the_fixed_gain_law_stays_available():
    fixed = ControllerParams(law="twisting")
    sim = PlantSimulation(h=1e-3, f=0.5, controller=fixed)
    sim.advance(2000)
    assert np.all(sim.gain == fixed.K0)
    with pytest.raises(ValueError, match="controller law must be one of"):
        ControllerParams(law="pid").validate()
    with pytest.raises(ValueError, match="ratio"):
        ControllerParams(ratio=1.5).validate()


def test_tracking_at_half_a_hertz_and_the_controller_chatters():
    c1 = measure(h=1e-3, f=0.5)
    assert c1.rms_tracking_error < 2e-3
    # sliding-mode switching through valve lag and friction: a sustained oscillation
    # well above the reference frequency shows in the true velocity and acceleration
    assert c1.frequency > 5.0
    assert c1.velocity_amplitude > 1e-3 and c1.acceleration_amplitude > 0.1
    fixed = ControllerParams(law="twisting")
    f1 = measure(sim=PlantSimulation(h=1e-3, f=0.5, controller=fixed), h=1e-3)
    f5 = measure(sim=PlantSimulation(h=5e-3, f=0.5, controller=fixed, control_h=None), h=5e-3)
    assert f5.frequency > 5.0
    # a slower digital controller (the coupled experiment: control at h = 5 ms) holds its
    # switching longer: larger chattering
    assert f5.velocity_amplitude > f1.velocity_amplitude


def test_a_5_ms_stream_is_every_5th_sample_of_the_1_ms_run():
    one = _read_all(SimulatedRig(h=1e-3, duration=2.0, seed=3), 100)[0:]
    five = _read_all(SimulatedRig(h=5e-3, duration=2.0, seed=3), 20)
    cat = lambda bs, f: np.concatenate([f(b) for b in bs])  # noqa: E731
    for f in (lambda b: b.y, lambda b: b.truth.v, lambda b: b.truth.a, lambda b: b.analytic.y):
        np.testing.assert_array_equal(cat(five, f), cat(one, f)[::5])
    np.testing.assert_allclose(cat(five, lambda b: b.t), cat(one, lambda b: b.t)[::5], atol=1e-15)
    # the coupled experiment is another motion
    coupled = _read_all(SimulatedRig(h=5e-3, duration=2.0, seed=3, control_h=None), 20)
    assert not np.array_equal(cat(coupled, lambda b: b.truth.y), cat(five, lambda b: b.truth.y))


def test_the_sampling_period_must_be_a_multiple_of_the_control_period():
    assert PlantSimulation(h=5e-3, control_h=1e-3).k == 5
    assert PlantSimulation(h=2e-3, control_h=5e-4).substeps == 5  # 0.1 ms RK4 steps
    with pytest.raises(ValueError, match=r"h = 0\.0025 s must be an integer multiple .* 0\.001"):
        PlantSimulation(h=2.5e-3)
    with pytest.raises(ValueError, match="h = 0.001 s must be an integer multiple"):
        PlantSimulation(h=1e-3, control_h=2e-3)
    with pytest.raises(ValueError, match="control_h must be"):
        PlantSimulation(h=1e-3, control_h=-1.0)


def test_sensor_quantises_and_is_deterministic():
    sp = SensorParams()
    y = np.linspace(-0.05, 0.05, 1000)
    a = Sensor(sp, seed=3).measure(y)
    b = Sensor(sp, seed=3).measure(y)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a / sp.step, np.round(a / sp.step), atol=1e-6)
    assert np.std(a - y) == pytest.approx(np.sqrt(sp.noise_std**2 + sp.step**2 / 12), rel=0.1)
    assert not np.array_equal(a, Sensor(sp, seed=4).measure(y))


def test_a_sensors_noise_does_not_depend_on_how_it_is_asked_for():
    """Drawn ahead in blocks or not, in calls of any size, strided or one rig at a time
    in a SensorArray: the same samples bit for bit as one call over the whole record."""
    from plant.sensor import DRAW_BLOCK, SensorArray

    sp = SensorParams()
    y = np.linspace(-0.05, 0.05, 3 * DRAW_BLOCK + 17)  # crosses several blocks
    whole = Sensor(sp, seed=3).measure(y)
    pieces = Sensor(sp, seed=3)
    cuts = [0, 1, 2, 700, DRAW_BLOCK + 5, DRAW_BLOCK + 6, 2500, len(y)]
    got = np.concatenate([pieces.measure(y[a:b]) for a, b in itertools.pairwise(cuts)])
    np.testing.assert_array_equal(got, whole)
    strided = Sensor(sp, seed=3).measure(y[::4], stride=4)  # every 4th of the full stream
    np.testing.assert_array_equal(strided, whole[::4])
    rigs = np.stack([y, -y, 0.5 * y], axis=1)  # (n, 3): three rigs, seeds 3, 4, 5
    array = SensorArray([Sensor(sp, seed=s) for s in (3, 4, 5)])
    one_at_a_time = np.array([array.measure(row) for row in rigs])
    for i, seed in enumerate((3, 4, 5)):
        np.testing.assert_array_equal(
            one_at_a_time[:, i], Sensor(sp, seed=seed).measure(rigs[:, i])
        )
    with pytest.raises(ValueError, match="share their parameters"):
        SensorArray([Sensor(sp), Sensor(SensorParams(bits=12))])


def _read_all(src, n):
    return [b for batches in src.batches(n) for b in batches]


@pytest.mark.parametrize("cls", [SimulatedRig, ReferenceSource])
def test_same_seed_same_samples_whatever_the_block_size(cls):
    a = _read_all(cls(duration=0.5, seed=7, rigs=2), 10)
    b = _read_all(cls(duration=0.5, seed=7, rigs=2), 137)
    for rig in ("rig0", "rig1"):
        ya = np.concatenate([x.y for x in a if x.rig == rig])
        yb = np.concatenate([x.y for x in b if x.rig == rig])
        np.testing.assert_array_equal(ya, yb)
        assert len(ya) == 500
    # rig i of a multi-rig run equals a single-rig run with seed + i
    one = _read_all(cls(duration=0.5, seed=8, rigs=1), 50)
    np.testing.assert_array_equal(
        np.concatenate([x.y for x in one]), np.concatenate([x.y for x in a if x.rig == "rig1"])
    )


def test_bad_simulation_parameters_are_named():
    with pytest.raises(ValueError, match="h must"):
        PlantSimulation(h=0.0)
    with pytest.raises(ValueError, match="A must"):
        PlantSimulation(A=0.3)
    with pytest.raises(ValueError, match="M must"):
        PlantSimulation(rig=dataclasses.replace(RigParams(), M=-1.0))
    with pytest.raises(ValueError, match="rigs must"):
        PlantSimulation(rigs=0)
