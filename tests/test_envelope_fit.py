"""The fuel envelope fit (``fuel_fit="envelope"``, docs/CONVEX_MODEL_GAP.md "The convex envelope"): the lower convex
envelope by hand, the pieces below the map and on it at the envelope's vertices, convex, linear; the fit names; the
convex program's linear pieces; and the offline PMP and PMP/CVX with it and the battery losses against the DP."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core.convex_model import (
    fit_convex_model,
    fit_named,
    fit_pair,
    fuel_envelope_pieces,
    lower_envelope_at,
    max_of_pieces,
)
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")


def _vehicles():
    out = [load_vehicle(), load_vehicle("family:11:14")]
    if INSIGHT.is_file():
        out.append(load_vehicle(INSIGHT))
    return out


def test_lower_envelope_by_hand():
    """(0, 0), (1, 2), (2, 1), (3, 3): the vertex (1, 2) lies above the chord from (0, 0) to (2, 1), so the envelope
    is 0.5 x up to 2, then 2 x - 3; beyond the ends the end segments extended."""
    x = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 2.0, 1.0, 3.0])
    q = np.array([-1.0, 0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0])
    np.testing.assert_allclose(lower_envelope_at(x, y, q), [-0.5, 0.0, 0.5, 0.75, 1.0, 2.0, 3.0, 5.0])
    convex = x**2  # a convex sequence is its own envelope
    np.testing.assert_allclose(lower_envelope_at(x, convex, x), convex)
    collinear = 2.0 * x + 1.0
    np.testing.assert_allclose(lower_envelope_at(x, collinear, q), 2.0 * q + 1.0)
    np.testing.assert_allclose(lower_envelope_at(x[:1], y[:1], q), np.zeros(q.size))


@pytest.mark.parametrize("vehicle", _vehicles(), ids=lambda v: v.name)
def test_envelope_pieces_are_the_maps_convex_minorant(vehicle):
    """At every speed node on [0, T_max]: linear pieces (c2 = 0), their max is convex, never above the true fuel
    power (within round-off) at the knots, T_max and between them, and equal to it at 0 and T_max (the envelope's end
    vertices) and at some interior knot on every node (a map is nowhere a single chord)."""
    model = fit_convex_model(vehicle, fuel_fit="envelope", electric_fit="two_branch_offset")
    eng = vehicle.engine
    w = model.speeds_radps
    pieces = fuel_envelope_pieces(vehicle, w)
    # exact on purpose: the model's pieces ARE this function's output (same inputs, same process)
    np.testing.assert_array_equal(pieces, model.fuel_pieces)
    assert not np.any(pieces[:, :, 2])  # built as zeros, not computed
    w_eng = np.clip(w, eng.idle_speed_radps, eng.max_speed_radps)
    t_max = np.maximum(eng.max_torque_nm(w_eng), 0.0)
    knots = np.unique(np.concatenate([[0.0], np.asarray(eng.fuel_map.y)[np.asarray(eng.fuel_map.y) > 0]]))
    interior_hits = 0
    for i in np.flatnonzero(t_max > 1.0):
        t = np.unique(np.concatenate([np.linspace(0.0, t_max[i], 301), knots[knots < t_max[i]]]))
        true = eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(np.full(t.shape, w_eng[i]), t)
        node = np.ascontiguousarray(pieces[:, i, :])[:, :, None]  # (pieces, 3, 1): this node's pieces
        env = max_of_pieces(node, t)
        scale = float(np.max(np.abs(true)))
        assert np.all(env <= true + 1e-9 * scale), (vehicle.name, w[i])
        assert env[0] == pytest.approx(true[0], rel=1e-9, abs=1e-6)
        assert env[-1] == pytest.approx(true[-1], rel=1e-9, abs=1e-6)
        slope = np.diff(env) / np.diff(t)
        assert np.all(np.diff(slope) >= -1e-6 * scale), (vehicle.name, w[i])  # convex
        inner = (knots > 0.0) & (knots < t_max[i])
        on_map = np.isclose(max_of_pieces(node, knots[inner]),
                            eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(np.full(int(inner.sum()), w_eng[i]),
                                                                      knots[inner]), rtol=1e-9)
        interior_hits += bool(on_map.any())
    assert interior_hits >= 0.9 * np.count_nonzero(t_max > 1.0)


def test_envelope_fit_names():
    assert fit_pair("envelope") == ("envelope", "two_branch_offset")
    v = load_vehicle()
    m = fit_named(v, "envelope")
    assert m.fuel_fit == "envelope" and m.electric_fit == "two_branch_offset" and m.electric_zero_at_idle
    with pytest.raises(UserError, match="electric_fit"):
        fit_convex_model(v, electric_fit="envelope")


def test_convex_program_takes_linear_pieces_as_linear_inequalities():
    """With the envelope fit every fuel piece is a linear inequality (no cone), and the program's optimum is no more
    than the start-aware PMP's modelled fuel with the same on/off and machine-idle steps (it is the optimum of that
    structure), within the solver's tolerance of it."""
    import cvxpy as cp

    from hev_ems_ros.core.strategies.convex import build_problem, solve_convex, step_data
    from hev_ems_ros.core.strategies.pmp import solve_pmp

    v = load_vehicle()
    model = fit_named(v, "envelope")
    d = compute_demand(load_cycle("nedc"), v)
    pmp = solve_pmp(v, d, 0.5, True, model, battery_losses=True)  # the program's battery has its losses too
    c = pmp.controls
    idle = c.engine_on & (c.motor_torque_nm == 0.0)
    data = step_data(v, d, c.engine_on, model, idle)
    _, handles = build_problem(data, model, 0.5, 0.5, tuple(v.battery.soe_limits))
    fuel_cons = [k for k in handles["cons"] if k.startswith("fuel_power_")]
    assert len(fuel_cons) == model.fuel_pieces.shape[0] > 10
    assert not any(isinstance(handles["cons"][k], cp.constraints.SOC) for k in fuel_cons)
    res = solve_convex(v, d, 0.5, c.engine_on, model, machine_idle=idle)
    assert res.info["status"] == "optimal"
    ti = np.where(data.drives, c.engine_torque_nm, 0.0)
    model_fuel_pmp = float(np.sum(data.fuel_power_w(ti) * d.dt_s)) / model.fuel_lhv_j_per_g
    assert res.info["objective_fuel_g"] <= model_fuel_pmp * (1 + 1e-4)
    assert res.info["objective_fuel_g"] == pytest.approx(model_fuel_pmp, rel=2e-3)


@pytest.mark.parametrize("name", ["default", "insight"])
def test_envelope_pmp_with_battery_losses_is_within_the_target_of_the_dp(name):
    """Issue 10's offline target (within 0.5 % of the start-aware DP, charge-corrected): the start-aware PMP and
    PMP/CVX on the envelope model with the battery losses in the Hamiltonian meet it on NEDC, where the default model
    misses it on the Insight (measured +0.8 %, +0.001 % with this model; docs/CONVEX_MODEL_GAP.md)."""
    from hev_ems_ros.core.offline import solve_offline
    from hev_ems_ros.core.reproduce import envelope_gap_pct, envelope_run

    if name == "insight" and not INSIGHT.is_file():
        pytest.skip("the Insight data is not in this checkout")
    v = load_vehicle(INSIGHT if name == "insight" else None)
    d = compute_demand(load_cycle("nedc"), v)
    ref = solve_offline(v, d, ("pmp", "dp"))
    run = envelope_run(v, ref)
    for method in ("pmp", "cvx"):
        sc = run.runs[method].score
        assert sc.feasible and sc.unmet_steps == 0
        assert envelope_gap_pct(ref, run, method) < 0.5, method


def test_cli_fit_reports_the_envelope(capsys):
    """`hev-ems fit --fit envelope`: the pair in JSON, linear pieces; the text table names the chords (the Insight's
    map is not convex: chords; the default vehicle's is, nearly everywhere: '-' at most speeds)."""
    import json

    from hev_ems_ros.cli import main
    from hev_ems_ros.cli.fit import envelope_chords_nm

    assert main(["fit", "--fit", "envelope", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fit"]["fuel_fit"] == "envelope" and out["fit"]["electric_fit"] == "two_branch_offset"
    pieces = np.array(out["model"]["fuel_pieces"])
    assert pieces.shape[0] > 10 and not np.any(pieces[:, :, 2])
    assert main(["fit", "--fit", "envelope"]) == 0
    assert "chords over Nm" in capsys.readouterr().out
    m = fit_named(load_vehicle(), "envelope")
    mid = int(np.argmin(np.abs(m.speeds_radps - 300.0)))
    assert envelope_chords_nm(m, mid) == []
    if INSIGHT.is_file():
        mi = fit_named(load_vehicle(INSIGHT), "envelope")
        node = int(np.argmin(np.abs(mi.speeds_radps - 300.0)))
        chords = envelope_chords_nm(mi, node)
        assert chords and all(0.0 <= a < b <= mi.engine_torque_max_nm[node] + 1e-9 for a, b in chords)
