"""Analytical PMP (hev_ems_ros/core/strategies/pmp.py): Eq. 28 and its clipping, the on/off rule and the
threshold erratum, balanced splits, the equivalence factor and switching time, scalar == vectorised."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hev_ems_ros.core.convex_model import fit_convex_model
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import InfeasibleError, SolverError, UserError
from hev_ems_ros.core.evaluate import evaluate
from hev_ems_ros.core.strategies import pmp, rule
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")  # the bundled copy


def _vehicles():
    out = [pytest.param("default", id="default")]
    out.append(pytest.param(str(INSIGHT), id="insight",
                            marks=pytest.mark.skipif(not INSIGHT.is_file(), reason=f"{INSIGHT} absent")))
    return out


_CACHE: dict = {}
FITS = ["two_branch", "quadratic"]  # our default (piecewise) model and the paper's single quadratics
ANY_PIECES = FITS + ["max4"]  # the closed form per interval holds for any number of pieces (4 fuel, 4 electric)


def _setup(name: str, fit: str = "two_branch"):
    """(vehicle, model, NEDC demand, {engine_onoff: StrategyResult}) cached per vehicle and fit."""
    if (name, fit) not in _CACHE:
        v = load_vehicle() if name == "default" else load_vehicle(name)
        v = v.without_start_cost()  # the paper's PMP (start-aware PMP: tests/test_engine_start.py)
        m = fit_convex_model(v, fuel_fit=fit, electric_fit=fit)
        d = compute_demand(load_cycle("nedc"), v)
        res = {onoff: pmp.solve_pmp(v, d, engine_onoff=onoff, model=m) for onoff in (False, True)}
        _CACHE[(name, fit)] = (v, m, d, res)
    return _CACHE[(name, fit)]


def _frozen_window(m):
    i_max = min(m.i_max_a, m.ocv_v / (2 * m.r_ohm))
    return m.ocv_v * m.i_min_a - m.r_ohm * m.i_min_a**2, m.ocv_v * i_max - m.r_ohm * i_max**2


def _random_traction(v, m, n, rng, below_idle_share=0.2):
    """Random coupled / slipping traction points: speed, torque, gear."""
    w_idle, w_max = m.engine_idle_speed_radps, m.engine_max_speed_radps
    w = rng.uniform(w_idle, w_max, n)
    slip = rng.random(n) < below_idle_share
    w[slip] = rng.uniform(1.0, w_idle, slip.sum())
    t_top = v.engine.max_torque_nm(np.clip(w, w_idle, w_max)) + v.machine.max_torque_nm(w)
    t = rng.uniform(0.0, 1.05, n) * t_top
    return w, t, np.ones(n, dtype=int)


def _h_on_grid(v, m, w, t, s, n_grid=20001, losses=False):
    """Min over a fine T_e grid of H_on on the feasible set, computed here from first principles."""
    k = m.speed_ratio_to_engine
    w_eng = min(max(w, m.engine_idle_speed_radps), m.engine_max_speed_radps)
    t_eng = float(v.engine.max_torque_nm(w_eng))
    te = np.linspace(float(v.machine.min_torque_nm(k * w)), float(v.machine.max_torque_nm(k * w)), n_grid)
    te = np.union1d(te, [0.0])  # the kink of the two-branch electric model
    ti = t - k * te
    p = m.electric_power_w(w, te) + m.accessory_power_w  # the model's own P_e (the max of its pieces)
    p_lo, p_hi = _frozen_window(m)
    ok = (ti >= 0) & (ti <= t_eng) & (p >= p_lo) & (p <= p_hi)
    if losses:
        i = (m.ocv_v - np.sqrt(np.maximum(m.ocv_v**2 - 4 * m.r_ohm * p, 0))) / (2 * m.r_ohm)
        elec = s * m.ocv_v * i
    else:
        elec = s * p
    h = m.fuel_power_w(w, ti) + elec
    return np.where(ok, h, np.inf), te, ok


@pytest.mark.parametrize("fit", ANY_PIECES)
@pytest.mark.parametrize("losses", [False, True], ids=["lossless", "battery_losses"])
@pytest.mark.parametrize("name", _vehicles())
def test_clipped_eq28_minimises_h_on_over_a_grid(name, losses, fit):
    """Closed form == grid search of H_on: the paper's Eq. 28 clipped, and for the piecewise model Eq. 28
    per interval of one piece pair (pmp.py docstring)."""
    v, m, _, _ = _setup(name, fit)
    rng = np.random.default_rng(1)
    w, t, g = _random_traction(v, m, 150, rng)
    s = rng.uniform(1.0, 4.0, w.size)
    checked = 0
    for k in range(w.size):
        on, ti, te, tb = pmp.pmp_decide(m, w[k:k + 1], t[k:k + 1], g[k:k + 1], s[k], engine_onoff=False,
                                        vehicle=v, battery_losses=losses)
        h, grid, ok = _h_on_grid(v, m, w[k], t[k], s[k], losses=losses)
        if not ok.any():
            continue  # demand beyond engine + machine + battery
        checked += 1
        p = float(m.electric_power_w(w[k], te[0])) + m.accessory_power_w
        if losses:
            i = (m.ocv_v - np.sqrt(m.ocv_v**2 - 4 * m.r_ohm * p)) / (2 * m.r_ohm)
            elec = s[k] * m.ocv_v * i
        else:
            elec = s[k] * p
        h_pmp = float(m.fuel_power_w(w[k], ti[0])) + elec
        assert on[0] and tb[0] == 0.0
        assert ti[0] == pytest.approx(t[k] - te[0], abs=1e-9)  # k_em = 1 here; balanced
        step = grid[1] - grid[0]
        assert grid[ok].min() - step <= te[0] <= grid[ok].max() + step  # feasible (to the grid's resolution)
        assert h_pmp <= h.min() + 1e-9 * abs(h.min()) + 1e-6
    assert checked > 100


@pytest.mark.parametrize("fit", FITS)
@pytest.mark.parametrize("name", _vehicles())
def test_engine_state_minimises_the_hamiltonian(name, fit):
    v, m, _, _ = _setup(name, fit)
    rng = np.random.default_rng(2)
    w, t, g = _random_traction(v, m, 3000, rng)
    s = 2.5
    on, ti, te, _ = pmp.pmp_decide(m, w, t, g, s, engine_onoff=True, vehicle=v)
    _, ti1, te1, _ = pmp.pmp_decide(m, w, t, g, s, engine_onoff=False, vehicle=v)
    pa = m.accessory_power_w
    h_on = m.fuel_power_w(w, ti1) + s * (m.electric_power_w(w, te1) + pa)
    p_off = m.electric_power_w(w, t) + pa
    h_off = s * p_off
    p_lo, p_hi = _frozen_window(m)
    off_ok = (t <= v.machine.max_torque_nm(w)) & (p_off <= p_hi) & (p_off >= p_lo)
    expect_on = ~off_ok | (h_on <= h_off)
    assert np.array_equal(on, expect_on)
    assert np.all(ti[~on] == 0.0) and np.allclose(te[~on], t[~on])
    assert 0.05 < on.mean() < 0.95  # both states occur


@pytest.mark.parametrize("name", _vehicles())
def test_thresholds_erratum(name):
    """Where no limit is active the corrected thresholds are the Hamiltonian comparison; the printed ones are not.
    (Eq. 32-33 are the paper's single-quadratic formulas: checked on that variant.)"""
    v, m, _, _ = _setup(name, "quadratic")
    assert m.speed_ratio_to_engine == 1.0
    rng = np.random.default_rng(3)
    n = 40000
    w = rng.uniform(m.engine_idle_speed_radps, m.engine_max_speed_radps, n)
    s = rng.choice([1.5, 2.0, 2.5, 3.0, 3.5, 4.0], n)
    a0, a1, a2, b0, b1, b2 = m.coefficients(w)
    t1, t2 = pmp.eq32_engine_on_thresholds(a0, a1, a2, b1, b2, s)
    t = rng.uniform(0.3, 1.5, n) * t2
    g = np.ones(n, dtype=int)
    st = pmp.prepare_steps(m, w, t, g, v)
    k = m.speed_ratio_to_engine
    te_star = np.array([rule.eq28_machine_torque(-k * (a1[j] + 2.0 * a2[j] * t[j]), k * k * a2[j], b1[j], b2[j], s[j])
                        for j in range(n)])
    # no limit active: both states feasible, Eq. 28 strictly inside the on-interval; T_dem >= 0 because
    # when braking docs/PLANT.md's rule (T_i = 0, regenerate) overrides the Hamiltonian's wish to charge
    free = (b2 > 0) & st.off_ok & st.on_ok & (te_star > st.te_lo) & (te_star < st.te_hi) & (t >= 0)
    assert free.sum() > 2000
    on = np.zeros(n, bool)
    for si in np.unique(s):
        sel = s == si
        on[sel] = pmp.pmp_decide(m, w[sel], t[sel], g[sel], si, vehicle=v)[0]
    by_threshold = (t <= t1) | (t >= t2)
    assert np.array_equal(on[free], by_threshold[free])
    assert 0.1 < on[free].mean() < 0.9
    p1, p2 = pmp.eq32_engine_on_thresholds(a0, a1, a2, b1, b2, s, printed=True)
    by_printed = (t <= p1) | (t >= p2)
    assert np.count_nonzero(by_printed[free] != on[free]) > 0.05 * free.sum()


@pytest.mark.parametrize("fit", FITS)
@pytest.mark.parametrize("engine_onoff", [False, True], ids=["always_on", "onoff"])
@pytest.mark.parametrize("name", _vehicles())
def test_every_split_balances_and_the_plant_flags_nothing(name, engine_onoff, fit):
    v, m, d, res = _setup(name, fit)
    r = res[engine_onoff]
    c = r.controls
    k = v.machine.speed_ratio_to_engine
    w, t = d.shaft_speed_radps, d.shaft_torque_nm
    drives = c.engine_on & (w > 0) & (d.gear > 0)
    resid = t - (k * c.motor_torque_nm + np.where(drives, c.engine_torque_nm, 0.0) + c.brake_torque_nm)
    assert np.max(np.abs(resid) / np.maximum(1, np.abs(t))) < 1e-9
    assert np.all(c.brake_torque_nm <= 0.0) and np.all(c.engine_torque_nm >= 0.0)
    assert np.all(c.engine_torque_nm[~c.engine_on] == 0.0)
    assert np.all(c.brake_torque_nm[t >= 0] == 0.0)
    w_eng = np.clip(w, v.engine.idle_speed_radps, v.engine.max_speed_radps)
    assert np.all(c.engine_torque_nm <= v.engine.max_torque_nm(w_eng) + 1e-9)
    assert np.all(c.motor_torque_nm <= v.machine.max_torque_nm(k * w) + 1e-9)
    assert np.all(c.motor_torque_nm >= v.machine.min_torque_nm(k * w) - 1e-9)
    if engine_onoff:
        assert 0.05 < c.engine_on.mean() < 0.9
        assert not c.engine_on[t < 0].any()  # braking: on would only burn a0
    else:
        assert c.engine_on.all()
    score, plant = evaluate(v, d, c, 0.5)
    assert score.feasible
    assert np.all(plant.flags == 0), "the plant had to change a commanded split"
    assert abs(r.info["soe_final_model"] - 0.5) < 1e-4
    # the plant is not the convex model, but close; measured: <= 0.008 (paper's fits), 0.031 (two-branch,
    # default vehicle on/off: the motoring branch through the origin underestimates small-torque P_e)
    assert abs(score.soe_final - 0.5) < (0.02 if fit == "quadratic" else 0.04)


@pytest.mark.parametrize("name", _vehicles())
def test_onoff_cuts_fuel_against_always_on(name):
    v, m, d, res = _setup(name)
    s_ref = res[True].info["equivalence_factor"]
    on_always = evaluate(v, d, res[False].controls, 0.5, s_ref)[0]
    on_off = evaluate(v, d, res[True].controls, 0.5, s_ref)[0]
    assert on_always.feasible and on_off.feasible
    assert on_off.fuel_corrected_l_per_100km < 0.85 * on_always.fuel_corrected_l_per_100km


@pytest.mark.parametrize("fit", FITS)
@pytest.mark.parametrize("name", _vehicles())
def test_switching_time_meets_the_target(name, fit):
    v, m, d, res = _setup(name, fit)
    info = res[True].info
    s1, s2 = info["s1"], info["s2"]
    if fit == "quadratic" or name != "default":  # the default vehicle's piecewise model meets 0.5 at a continuous s
        assert s1 is not None and s1 < s2 and (s2 - s1) <= 1e-9 * s2
        f1, f2 = pmp.final_soe_vs_s(m, d, [s1, s2], vehicle=v)
        assert f1 < 0.5 < f2  # the target lies inside the jump of SoE_N(s)
        assert d.time_s[0] <= info["switching_time_s"] <= d.time_s[-1] + d.dt_s[-1]
    # recompute the convex model's SoE from the returned controls, independently of pmp.py
    c = res[True].controls
    te = c.motor_torque_nm
    p = m.electric_power_w(d.shaft_speed_radps, te) + m.accessory_power_w
    i = (m.ocv_v - np.sqrt(m.ocv_v**2 - 4 * m.r_ohm * p)) / (2 * m.r_ohm)
    soe_n = 0.5 - np.sum(m.ocv_v * i * d.dt_s) / m.energy_j
    assert abs(soe_n - 0.5) < 1e-4
    # another target, same machinery
    r = pmp.solve_pmp(v, d, model=m, soe_target=0.52)
    assert abs(r.info["soe_final_model"] - 0.52) < 1e-4


@pytest.mark.parametrize("name", _vehicles())
def test_soe_final_is_monotone_in_s_continuous_always_on_and_jumps_with_onoff(name):
    """The paper's Fig. 5: SoE_N(s) at constant s, on a fine grid around each s*."""
    v, m, d, res = _setup(name)
    steps = {}
    for onoff in (False, True):
        s0 = res[onoff].info["equivalence_factor"]
        f = pmp.final_soe_vs_s(m, d, np.linspace(s0 - 0.02, s0 + 0.02, 2001), engine_onoff=onoff, vehicle=v)
        steps[onoff] = np.diff(f)
        assert np.all(steps[onoff] >= -1e-12)
    assert steps[False].max() < 3.0 * np.median(steps[False])  # continuous
    assert steps[True].max() > max(0.01, 1000.0 * np.median(steps[True]))  # a jump
    assert res[False].info["s1"] is None


def test_fast_soe_path_equals_the_full_decision():
    v, m, d, _ = _setup("default")
    st = pmp.prepare_steps(m, d.shaft_speed_radps, d.shaft_torque_nm, d.gear, v)
    for onoff in (False, True):
        sm = pmp.SoeModel(st, d.dt_s, m.energy_j, 0.5, onoff, False)
        for s in (0.0, 0.7, 2.3, 2.7877, 9.0):
            assert sm.final(s) == pytest.approx(sm.evaluate(s)[0], abs=1e-13)


def _short_demand(d, n):
    fields = {f.name: getattr(d, f.name) for f in dataclasses.fields(d)}
    for key, val in fields.items():
        if isinstance(val, np.ndarray):
            fields[key] = val[:n]
    fields["distance_m"] = float(np.sum(d.speed_mps[:n] * d.dt_s[:n]))
    return type(d)(**fields)


def test_unreachable_target_and_bracket_edge_raise_clear_errors(monkeypatch):
    v, m, d, _ = _setup("default")
    short = _short_demand(d, 60)  # one minute of the urban part: little room to move the SoE
    with pytest.raises(InfeasibleError, match=r"unreachable.*SoE_N in \[.*above it"):
        pmp.solve_pmp(v, short, model=m, soe_target=0.7)
    with pytest.raises(InfeasibleError, match=r"unreachable.*SoE_N in \[.*below it"):
        pmp.solve_pmp(v, short, model=m, soe_target=0.3)
    with pytest.raises(UserError, match="soe_limits"):
        pmp.solve_pmp(v, short, model=m, soe_target=0.99)
    # a narrower search range cannot bracket the NEDC solution (s* ~ 2.3) ...
    monkeypatch.setattr(pmp, "S_MAX", 1.5)
    with pytest.raises(InfeasibleError, match="s in \\[0, 1.5\\]"):
        pmp.solve_pmp(v, d, model=m, engine_onoff=False)
    # ... and a target met only at its widest s is an edge, not an optimum
    monkeypatch.setattr(pmp, "S_MAX", 2.2)
    top = float(pmp.final_soe_vs_s(m, d, [2.2], engine_onoff=False, vehicle=v)[0])
    assert 0.25 < top < 0.5
    with pytest.raises(SolverError, match="edge of its bracket"):
        pmp.solve_pmp(v, d, model=m, soe_target=top, engine_onoff=False, respect_plant_battery=False)


@pytest.mark.parametrize("fit", ANY_PIECES)
@pytest.mark.parametrize("use_vehicle", [True, False], ids=["vehicle_limits", "model_limits"])
@pytest.mark.parametrize("name", _vehicles())
def test_scalar_rule_equals_vectorised(name, use_vehicle, fit):
    v, m, _, _ = _setup(name, fit)
    veh = v if use_vehicle else None
    one_step = pmp.ScalarPmpRule(m, veh)
    rng = np.random.default_rng(4)
    n = 3000
    w, t, g = _random_traction(v, m, n, rng)
    # add braking, standstill, neutral, over-speed points
    w[:300] = rng.uniform(1.0, m.engine_max_speed_radps, 300)
    t[:300] = -rng.uniform(0.0, 200.0, 300)
    w[300:350] = 0.0
    t[300:350] = 0.0
    g[350:400] = 0
    w[350:400] = 0.0
    w[400:450] = rng.uniform(m.engine_max_speed_radps, 1.2 * m.engine_max_speed_radps, 50)
    window = (0.6 * pmp.battery_power_limits_w(m)[0], 0.5 * pmp.battery_power_limits_w(m)[1])
    for onoff, bw in ((False, None), (True, None), (True, window)):
        s = 2.6
        on, ti, te, tb = pmp.pmp_decide(m, w, t, g, s, engine_onoff=onoff, vehicle=veh, battery_window_w=bw)
        for k in range(n):
            o, a, b, c = one_step.decide(float(w[k]), float(t[k]), int(g[k]), s, onoff, bw)
            assert o == bool(on[k]), k
            if use_vehicle:  # Curve.scalar and np.interp may round the torque limits differently (1 ulp)
                assert (a, b, c) == pytest.approx((ti[k], te[k], tb[k]), abs=1e-9), k
            else:  # the same numbers into the same rule (rule.py): bit for bit
                assert (a, b, c) == (ti[k], te[k], tb[k]), k


def test_solve_result_shape_and_info():
    v, m, d, res = _setup("default")
    r = res[True]
    assert r.method == "pmp" and r.engine_onoff is True and len(r.controls) == d.steps
    for key in ("equivalence_factor", "s1", "s2", "switching_time_s", "iterations", "variant", "soe_final_model"):
        assert key in r.info
    assert r.info["variant"] == "lossless"
    lossy = pmp.solve_pmp(v, d, model=m, battery_losses=True)
    assert lossy.info["variant"] == "battery_losses"
    assert abs(lossy.info["soe_final_model"] - 0.5) < 1e-4
    assert evaluate(v, d, lossy.controls, 0.5)[0].feasible


@pytest.mark.skipif(not INSIGHT.is_file(), reason=f"{INSIGHT} absent")
@pytest.mark.parametrize("onoff", [False, True])
def test_plant_soe_target_meets_the_target_on_the_plant(onoff):
    """Option ``plant_soe_target``: the model target is shifted until the PLANT's final SoE is within 1e-3
    of the target (the plain solve misses it by more); the model SoE then ends at the shifted target."""
    v, m, d, res = _setup(str(INSIGHT))
    plain_plant = evaluate(v, d, res[onoff].controls, 0.5)[0].soe_final
    r = pmp.solve_pmp(v, d, engine_onoff=onoff, model=m, plant_soe_target=True)
    score = evaluate(v, d, r.controls, 0.5)[0]
    assert abs(plain_plant - 0.5) > 2e-3  # the plain solve misses on the plant (else the test proves nothing)
    assert abs(score.soe_final - 0.5) <= 1e-3 and score.feasible
    assert r.info["soe_final_plant"] == pytest.approx(score.soe_final, abs=1e-12)
    assert r.info["plant_soe_matched"] is True and 1 <= r.info["plant_soe_iterations"] <= 4
    assert r.info["soe_target"] == 0.5
    assert r.info["soe_final_model"] == pytest.approx(r.info["soe_target_model"], abs=1e-4)
    assert abs(r.info["soe_target_model"] - 0.5) > 2e-3
    assert r.cpu_s >= res[onoff].cpu_s * 0.5


@pytest.mark.skipif(not INSIGHT.is_file(), reason=f"{INSIGHT} absent")
def test_plant_soe_target_other_target_and_default_unchanged():
    v, m, d, res = _setup(str(INSIGHT))
    r = pmp.solve_pmp(v, d, engine_onoff=True, model=m, soe_target=0.55, plant_soe_target=True)
    assert abs(evaluate(v, d, r.controls, 0.5)[0].soe_final - 0.55) <= 1e-3
    again = pmp.solve_pmp(v, d, engine_onoff=True, model=m, plant_soe_target=False)
    for name in ("engine_on", "engine_torque_nm", "motor_torque_nm", "brake_torque_nm"):
        np.testing.assert_array_equal(getattr(again.controls, name), getattr(res[True].controls, name))
    assert "plant_soe_target" not in again.info and "soe_final_plant" not in again.info
    assert again.info["soe_target"] == 0.5 and again.info["equivalence_factor"] == res[True].info["equivalence_factor"]


def test_eq28_is_the_papers_formula_for_one_quadratic():
    """rule.eq28_machine_torque in the H-coefficient form equals the printed Eq. 28 (generalised to k_em)
    and is +-inf where H_on is not strictly convex."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        a1, a2, b1, b2 = rng.uniform(1e3, 5e3), rng.uniform(0.1, 3.0), rng.uniform(50.0, 150.0), rng.uniform(0.0, 2.0)
        t, s, k = rng.uniform(-50.0, 150.0), rng.uniform(0.5, 5.0), rng.choice([1.0, 1.7])
        printed = (2 * k * a2 * t + k * a1 - s * b1) / (2 * (k * k * a2 + s * b2))
        got = rule.eq28_machine_torque(-k * (a1 + 2 * a2 * t), k * k * a2, b1, b2, s)
        assert got == pytest.approx(printed, rel=1e-12, abs=1e-9)
    assert rule.eq28_machine_torque(-1.0, 0.0, 0.0, 0.0, 1.0) == np.inf
    assert rule.eq28_machine_torque(1.0, 0.0, 0.0, 0.0, 1.0) == -np.inf
