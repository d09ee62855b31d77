"""The offset electric fit (``electric_fit="two_branch_offset"``, docs/CONVEX_MODEL_GAP.md "offset"): its least
squares, offsets >= 0, convex pieces in the right order, P_e(0) = 0 exactly; the rule's machine-idle candidate
against a brute-force grid on the model; the convex program with machine-idle steps; through-origin fits unchanged."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs
from scipy.optimize import lsq_linear

from hev_ems_ros.core.convex_model import (
    electric_power_of_pieces,
    fit_convex_model,
    fit_offset_branches,
    fit_pair,
    fit_report,
    max_of_pieces,
)
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.evaluate import evaluate
from hev_ems_ros.core.strategies.pmp import (
    ScalarPmpRule,
    battery_power_limits_w,
    pmp_decide,
    solve_pmp,
    step_limits,
)
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")
OFFSET = "two_branch_offset"
FAMILY = "family:11:14"  # 55 kW machine whose efficiency falls at small torque (the case behind the fit)


@pytest.fixture(scope="module")
def family():
    vehicle = load_vehicle(FAMILY)
    return vehicle, fit_convex_model(vehicle, electric_fit=OFFSET), fit_convex_model(vehicle)


def _vehicles():
    out = [load_vehicle(), load_vehicle(FAMILY)]
    if INSIGHT.is_file():
        out.append(load_vehicle(INSIGHT))
    return out


# -- the fit ---------------------------------------------------------------------------------------


def test_least_squares_matches_bounded_solver():
    """Without an order fix to make (the motoring slope above the generating one), the pieces are the bounded
    least squares of both branches with one b0 (scipy's lsq_linear on the same design)."""
    rng = np.random.default_rng(3)
    n, m = 12, 30
    t_gen = np.linspace(-80.0, 0.0, m)[None].repeat(n, 0) * rng.uniform(0.5, 1.5, (n, 1))
    t_mot = np.linspace(0.0, 90.0, m)[None].repeat(n, 0) * rng.uniform(0.5, 1.5, (n, 1))
    b0 = rng.uniform(-300.0, 900.0, (n, 1))  # some rows want a negative offset: the bound b0 >= 0 binds there
    c2 = rng.uniform(-0.5, 0.5, (n, 2))  # and some a concave branch: c2 = 0 there
    p_gen = b0 + 150.0 * t_gen + c2[:, :1] * t_gen**2 + rng.normal(0.0, 30.0, t_gen.shape)
    p_mot = b0 + 250.0 * t_mot + c2[:, 1:] * t_mot**2 + rng.normal(0.0, 30.0, t_mot.shape)
    p_gen[:, -1] = p_mot[:, 0] = 0.0  # the samples at T = 0 (P_e = 0) are not fitted
    gen, mot = fit_offset_branches(t_gen, p_gen, t_mot, p_mot)
    bound_hit = compared = 0
    for r in range(n):
        tg, tm = t_gen[r, :-1], t_mot[r, 1:]
        a = np.zeros((2 * (m - 1), 5))
        a[: m - 1] = np.stack([np.ones_like(tg), tg, tg**2, 0 * tg, 0 * tg], 1)
        a[m - 1:] = np.stack([np.ones_like(tm), 0 * tm, 0 * tm, tm, tm**2], 1)
        y = np.concatenate([p_gen[r, :-1], p_mot[r, 1:]])
        ref = lsq_linear(a, y, bounds=([0, -np.inf, 0, -np.inf, 0], np.inf), tol=1e-12).x
        got = [gen[r, 0], gen[r, 1], gen[r, 2], mot[r, 1], mot[r, 2]]
        # q_mot - q_gen = T ((m1 - g1) + (m2 - g2) T) must be >= 0 at both ends for the max to pick the right branch
        ordered = all((ref[3] - ref[1]) + (ref[4] - ref[2]) * t >= 0.0 for t in (t_gen[r, 0], t_mot[r, -1]))
        if not ordered:  # the order fix changed this row: the pieces are in order now (checked at the ends)
            assert all((got[3] - got[1]) + (got[4] - got[2]) * t >= -1e-9 for t in (t_gen[r, 0], t_mot[r, -1]))
            continue
        compared += 1
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)
        bound_hit += int(ref[0] < 1e-9 or ref[2] < 1e-9 or ref[4] < 1e-9)
    assert compared >= 6 and bound_hit >= 2  # the test covers active bounds
    assert np.all(gen[:, 0] == mot[:, 0])


@pytest.mark.parametrize("vehicle", _vehicles(), ids=lambda v: v.name)
def test_offset_pieces_nonnegative_convex_ordered_and_zero_at_idle(vehicle):
    m = fit_convex_model(vehicle, electric_fit=OFFSET)
    assert m.fuel_fit == "two_branch" and m.electric_fit == OFFSET and m.electric_zero_at_idle
    gen, mot = m.electric_pieces
    assert np.all(gen[:, 0] >= 0.0) and np.array_equal(gen[:, 0], mot[:, 0])  # one offset, >= 0
    assert np.all(gen[:, 2] >= 0.0) and np.all(mot[:, 2] >= 0.0)
    for i in range(m.speeds_radps.size):
        t_gen = np.linspace(m.machine_torque_min_nm[i], 0.0, 100)
        t_mot = np.linspace(0.0, m.machine_torque_max_nm[i], 100)

        def q(c, t):
            return c[0] + t * (c[1] + c[2] * t)

        assert np.all(q(gen[i], t_gen) >= q(mot[i], t_gen) - 1e-6)  # the max is the right branch on each side
        assert np.all(q(mot[i], t_mot) >= q(gen[i], t_mot) - 1e-6)
    w = m.speeds_radps[1:]
    assert np.all(m.electric_power_w(w, 0.0) == 0.0)  # P_e(0) = 0 exactly, below the pieces
    assert np.all(max_of_pieces(m.electric_pieces_at(w), np.zeros_like(w)) == gen[1:, 0])
    np.testing.assert_array_equal(m.electric_power_w(w, 1.0), max_of_pieces(m.electric_pieces_at(w), np.ones_like(w)))


def test_offset_fit_follows_constant_losses(family):
    """The family vehicle's machine loses power at zero torque: a positive offset, and a smaller error than the
    through-origin branches."""
    vehicle, offset, two = family
    assert float(np.max(offset.electric_pieces[0, :, 0])) > 1000.0
    r_off, r_two = fit_report(offset, vehicle), fit_report(two, vehicle)
    assert r_off.elec_rms_w_overall < 0.7 * r_two.elec_rms_w_overall
    assert r_off.elec_max_rel_err_overall < r_two.elec_max_rel_err_overall


def test_fit_names():
    assert fit_pair(OFFSET) == ("two_branch", OFFSET)
    assert fit_pair("quadratic") == ("quadratic", "quadratic")
    with pytest.raises(UserError, match="fuel_fit"):
        fit_convex_model(load_vehicle(), fuel_fit=OFFSET)
    with pytest.raises(UserError, match="fit must be one of"):
        fit_pair("nope")


def test_through_origin_fits_unchanged_by_the_zero_rule():
    """For the two-branch and K-piece fits the zero rule changes no value (their pieces are 0 at T_e = 0), and
    the paper's quadratic keeps its b0 at T_e = 0 (no flag)."""
    v = load_vehicle()
    t = np.linspace(-60.0, 60.0, 121)
    w = np.full(t.shape, 300.0)
    for fit in ("two_branch", "max3"):
        m = fit_convex_model(v, fuel_fit=fit, electric_fit=fit)
        assert not m.electric_zero_at_idle
        ref = max_of_pieces(m.electric_pieces_at(w), t)
        np.testing.assert_array_equal(electric_power_of_pieces(m.electric_pieces_at(w), t, True), ref)
        np.testing.assert_array_equal(m.electric_power_w(w, t), ref)
    q = fit_convex_model(v, fuel_fit="quadratic", electric_fit="quadratic")
    assert not q.electric_zero_at_idle
    assert q.electric_power_w(300.0, 0.0) == pytest.approx(np.interp(300.0, q.speeds_radps, q.b0))


# -- the rule's machine-idle candidate ---------------------------------------------------------------


def _h(model, w, t_dem, on, ti, te, s, p_lo, p_hi, losses):
    p = float(model.electric_power_w(w, te)) + model.accessory_power_w
    fuel = float(model.fuel_power_w(w, ti)) if on else 0.0
    if losses:
        from hev_ems_ros.core.strategies.rule import eq7_battery_current

        return fuel + s * model.ocv_v * float(eq7_battery_current(p, model.ocv_v, model.r_ohm)), p
    return fuel + s * p, p


def _brute_force(model, vehicle, w, t_dem, s, onoff, losses, n=4001):
    """min H over a dense T_e grid of the feasible engine-on splits (T_e = 0 exactly included) and engine off."""
    ti_max, m_lo, m_hi, _ = step_limits(model, np.array([w]), np.array([3]), vehicle)
    ti_max, m_lo, m_hi = float(ti_max[0]), float(m_lo[0]), float(m_hi[0])
    p_lo, p_hi = battery_power_limits_w(model)
    k = model.speed_ratio_to_engine
    te = np.unique(np.concatenate([np.linspace(m_lo, m_hi, n), [0.0]]))
    ti = t_dem - k * te
    p = model.electric_power_w(np.full(te.shape, w), te) + model.accessory_power_w
    ok = (ti >= 0.0) & (ti <= ti_max) & (p >= p_lo) & (p <= p_hi)
    best = np.inf
    for x, y in zip(te[ok], ti[ok]):
        best = min(best, _h(model, w, t_dem, True, y, x, s, p_lo, p_hi, losses)[0])
    if onoff:
        x = t_dem / k
        h, pp = _h(model, w, t_dem, False, 0.0, x, s, p_lo, p_hi, losses)
        if m_lo <= x <= m_hi and p_lo <= pp <= p_hi:
            best = min(best, h)
    return best


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(w=hs.floats(110.0, 600.0), frac=hs.floats(0.0, 1.2), s=hs.floats(1.5, 4.5), onoff=hs.booleans(),
       losses=hs.booleans())
def test_rule_is_the_minimum_over_a_dense_grid_with_the_idle_point(family, w, frac, s, onoff, losses):
    """The rule's split costs no more than the best point of a dense grid over the feasible machine torques with
    T_e = 0 (P_e = 0) among them, and engine off; it is a feasible split of that set."""
    vehicle, model, _ = family
    ti_max = float(step_limits(model, np.array([w]), np.array([3]), vehicle)[0][0])
    t_dem = frac * ti_max
    on, ti, te, _ = (np.asarray(a)[0] for a in pmp_decide(model, [w], [t_dem], [3], s, onoff, vehicle,
                                                            battery_losses=losses))
    p_lo, p_hi = battery_power_limits_w(model)
    h_rule, p = _h(model, w, t_dem, bool(on), float(ti), float(te), s, p_lo, p_hi, losses)
    assert p_lo - 1e-6 <= p <= p_hi + 1e-6
    assert ti + model.speed_ratio_to_engine * te == pytest.approx(t_dem, abs=1e-6)
    h_grid = _brute_force(model, vehicle, w, t_dem, s, onoff, losses)
    assert h_rule <= h_grid + 1e-6 * max(1.0, abs(h_grid)) + 0.5  # 0.5 W: the grid's own resolution is finer


def test_rule_takes_machine_idle_and_the_online_rule_agrees(family):
    """On the family vehicle the idle candidate wins on many engine-on steps (through-origin fit: rarely), and the
    one-step rule of the online EMS gives the same decisions as the offline loops."""
    vehicle, model, two = family
    v = vehicle.without_start_cost()
    d = compute_demand(load_cycle("hwfet"), v)
    counts = {}
    for name, m in (("offset", model), ("two", two)):
        res = solve_pmp(v, d, model=m)
        c = res.controls
        counts[name] = int(np.count_nonzero(c.engine_on & (c.motor_torque_nm == 0.0) & (d.shaft_torque_nm > 0)))
    assert counts["offset"] > 5 * max(counts["two"], 1)
    s = 2.6
    on, ti, te, tb = pmp_decide(model, d.shaft_speed_radps, d.shaft_torque_nm, d.gear, s, True, v)
    rule = ScalarPmpRule(model, v)
    one = [rule.decide(float(w), float(t), int(g), s, True) for w, t, g in
           zip(d.shaft_speed_radps, d.shaft_torque_nm, d.gear)]
    np.testing.assert_array_equal(on, [x[0] for x in one])
    np.testing.assert_array_equal(te, [x[2] for x in one])
    np.testing.assert_array_equal(ti, [x[1] for x in one])
    assert rule.electric_power_fit(300.0, 0.0) == 0.0 and rule.electric_power_fit(300.0, 1e-3) > 100.0


def test_offset_model_meets_the_plant_soe_on_the_worst_case(family):
    """The finding behind the fit: with through-origin branches the PMP on family 11:14 HWFET ends far below its
    target on the plant (the model under-predicts the discharge); with the offset it ends near it."""
    vehicle, model, two = family
    d = compute_demand(load_cycle("hwfet"), vehicle)
    soe = {}
    for name, m in (("offset", model), ("two", two)):
        soe[name] = evaluate(vehicle, d, solve_pmp(vehicle, d, model=m).controls, 0.5)[0].soe_final
    assert soe["two"] < 0.4
    assert abs(soe["offset"] - 0.5) < 0.03


# -- the convex program with machine-idle steps --------------------------------------------------------


@pytest.mark.parametrize("name", ["default", FAMILY])
def test_convex_program_with_machine_idle_steps_matches_pmp(name):
    """Eq. 29 with the PMP's on/off AND machine-idle steps fixed (offset model): optimal, T_e = 0 on those steps,
    PMP's fitted fuel (the PMP is optimal for that structure) and, where the dual is identified, the PMP's s
    (battery-loss variant, the same Hamiltonian price). On the family vehicle's NEDC the PMP keeps the machine
    idle on all but one engine-on traction step, so the fixed-structure program hardly depends on the price of
    charge there and its dual is not unique (measured: 2.07 against the PMP's 2.84, same optimum): not checked."""
    from hev_ems_ros.core.strategies.convex import compare_equivalence_factor, solve_convex, step_data

    v = load_vehicle(name).without_start_cost()
    model = fit_convex_model(v, electric_fit=OFFSET)
    d = compute_demand(load_cycle("nedc"), v)
    pmp = solve_pmp(v, d, 0.5, True, model, battery_losses=True)
    c = pmp.controls
    idle = c.engine_on & (c.motor_torque_nm == 0.0)
    assert np.count_nonzero(idle & (d.shaft_speed_radps > 0)) > 20
    res = solve_convex(v, d, 0.5, c.engine_on, model, machine_idle=idle)
    assert res.info["status"] == "optimal" and res.info["machine_idle_steps"] == int(np.count_nonzero(idle))
    assert np.all(res.controls.motor_torque_nm[idle] == 0.0)
    if name == "default":
        check = compare_equivalence_factor(res.info["per_step"]["s_out"], pmp.info["equivalence_factor"],
                                           rel_tol=0.01)
        assert check["match"], check
    data = step_data(v, d, c.engine_on, model, idle)
    ti = np.where(data.drives, c.engine_torque_nm, 0.0)
    model_fuel_pmp = float(np.sum(data.fuel_power_w(ti) * d.dt_s)) / model.fuel_lhv_j_per_g
    assert res.info["objective_fuel_g"] <= model_fuel_pmp * (1 + 1e-6)
    assert model_fuel_pmp == pytest.approx(res.info["objective_fuel_g"], rel=5e-4)
    with pytest.raises(UserError, match="machine_idle"):
        solve_convex(v, d, 0.5, c.engine_on, model, machine_idle=idle[:-1])


def test_offline_hands_the_idle_steps_to_cvx(family):
    from hev_ems_ros.core.offline import solve_offline

    vehicle, model, two = family
    d = compute_demand(load_cycle("nedc"), vehicle)
    run = solve_offline(vehicle, d, ("pmp", "cvx"), model=model)
    assert "cvx" in run.runs, run.errors
    assert run.runs["cvx"].strategy.info["machine_idle_steps"] > 0
    run2 = solve_offline(vehicle, d, ("pmp", "cvx"), model=two)
    assert run2.runs["cvx"].strategy.info["machine_idle_steps"] == 0


def test_cli_fit_reports_the_offset_fit(capsys):
    import json

    from hev_ems_ros.cli import main

    assert main(["fit", "--fit", OFFSET, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fit"]["fuel_fit"] == "two_branch" and out["fit"]["electric_fit"] == OFFSET
    pieces = np.array(out["model"]["electric_pieces"])
    assert pieces.shape[0] == 2 and np.all(pieces[:, :, 0] >= 0.0) and np.max(pieces[:, :, 0]) > 0.0
    assert main(["fit", "--fit", OFFSET]) == 0
    text = capsys.readouterr().out
    assert "electric two_branch_offset" in text and "c0 W" in text and "P_e(0) = 0 exactly" in text


def test_switching_step_resolution_is_the_target_tolerance():
    """Start-aware PMP on the offset model with the battery losses, default vehicle NEDC: SoE_N(s) jumps and Eq. 34's
    switching step needs an SoE change no machine torque gives there (P_e jumps from 0 at idle to the offset). The
    solve used to stop with "misses the target" (0.499875); the miss is within that step's resolution, which is now
    the tolerance (reported), and the result is scored like any other."""
    v = load_vehicle()
    d = compute_demand(load_cycle("nedc"), v)
    res = solve_pmp(v, d, 0.5, True, fit_convex_model(v, electric_fit=OFFSET), battery_losses=True)
    from hev_ems_ros.core.strategies.pmp import SOE_TARGET_TOL

    tol, miss = res.info["soe_target_tolerance"], abs(res.info["soe_final_model"] - 0.5)
    assert res.info["s1"] is not None  # the jump and Eq. 34's switching step
    assert SOE_TARGET_TOL < miss <= tol  # beyond the plain tolerance (the old error), within the step's span
    assert tol < 2e-3  # one step's SoE change, not a free pass
    sc = evaluate(v, d, res.controls, 0.5)[0]
    assert sc.feasible and sc.unmet_steps == 0
