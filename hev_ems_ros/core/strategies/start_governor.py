"""Engine on/off of the online EMS with start cost and min times (docs/ONLINE_EMS.md, "Engine starts").

The PMP rule alone switches the engine whenever H_on and H_off cross, which on a real cycle means
dozens of 1-2 s engine runs. With a start model (docs/PLANT.md, Engine starts) every switch is priced
in the Hamiltonian's own units: a start costs C = H_f fuel_g + s electric_energy_j (J; its fuel and its
cranking energy at the current s). Without a preview of the cycle the EMS cannot know whether an
engine run or stop will last long enough to pay C back, so it uses the ski-rental rule, the best a
causal rule can guarantee (it never pays more than twice what hindsight would for each switch):

- engine off, starting would be better (H_off > H_on): accumulate A += (H_off - H_on) dt, the
  Hamiltonian the EMS loses by staying off; start when A >= ``start_cost_factor`` x C. Where pure
  electric cannot meet the demand (H_off infinite) the engine starts at once.
- engine on, stopping would be better (H_on > H_off; at a standstill or braking H_on - H_off is the
  idle fuel power): accumulate B += (H_on - H_off) dt; stop when B >= ``stop_cost_factor`` x C (a stop
  commits to a later start; ``braking_stop_cost_factor`` while braking, unless pure electric cannot give
  the road load of the present speed, ``braking_stop_needs_cruise``: the engine is needed again when the
  braking ends, and the stop factor applies).
- The accumulator restarts from 0 whenever the other state is the better one again (the evidence is gone).
- Amortised over the expected run: also start when the present advantage of the engine on times the
  expected length of an on-run reaches ``amortised_start_factor`` x C, (H_off - H_on) T_on >= f C.
  T_on is the moving average of the on-runs so far (weight ``expected_run_weight`` per run,
  ``expected_run_prior_s`` before the first; the off-runs' average is kept alongside): a strong advantage
  (a hard acceleration) starts the engine at once instead of after the accumulator has filled, a
  marginal one still has to accumulate. (The same for stops, with the expected off-run, was measured
  and not adopted: docs/ONLINE_EMS.md.)
- Min times are hard constraints: after a start the engine stays on ``min_on_s``, after a stop it stays
  off ``min_off_s`` (the off-run before the first start is exempt). The one exception is a demand that
  pure electric cannot meet inside ``min_off_s``: the engine starts (the plant counts the short off-run
  as a breach; the governor counts it too, as ``forced_breaches``).
- Stop reserve: a stop commits to ``min_off_s`` of pure electric, so no stop while pure electric
  (machine and battery limits at this step) gives less than (1 + ``stop_headroom``) times the shaft
  torque that holds the current speed while accelerating at ``stop_reserve_accel_mps2`` (road load and
  m a through the gear ratio, gearbox losses neglected). This is what keeps the forced starts of the
  previous point rare.

The candidates are the PMP rule's own (``rule.prepare_step`` / ``rule.decide_step`` /
``rule.best_engine_on_torque``): its decision at s, and the other engine state's split (the rule with
the engine always on, or the pure-electric split), so every split stays the rule's balanced one. One
numba call per step (``governed_step``) gives the rule's decision, both candidates, their
Hamiltonians and the switching rule's choice (``switch``).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..vehicle.model import Vehicle
from . import rule
from .pmp import OneStepDecision, ScalarPmpRule

MIN_TIME_TOLERANCE_S = 1e-9

# state vector of the switching rule (float64)
ST_ON, ST_RUN_S, ST_ACC_J, ST_STARTS, ST_FORCED, ST_RUN_ON_S, ST_RUN_OFF_S = range(7)
ST_SIZE = 7
# parameter vector
(P_START_FACTOR, P_STOP_FACTOR, P_BRAKING_FACTOR, P_STOP_AT_STANDSTILL, P_HEADROOM, P_RESERVE_ACCEL,
 P_START_FUEL_J, P_START_ELECTRIC_J, P_MIN_ON_S, P_MIN_OFF_S, P_HAS_START, P_AMORTISED_START, P_RUN_PRIOR_S,
 P_RUN_WEIGHT, P_BRAKING_CRUISE) = range(15)
PAR_SIZE = 15
# road vector: mass kg, rolling force N (m g c_rr), drag coefficient 0.5 rho A c_d (N s^2/m^2), wheel radius m
R_MASS, R_ROLL, R_DRAG, R_WHEEL = range(4)

_njit = numba.njit(cache=True, nogil=True)


@_njit
def reserve_torque_nm(road, ratios, w, gear, accel_mps2):
    """Shaft torque that holds the speed of shaft speed ``w`` in ``gear`` while accelerating at ``accel_mps2``:
    (rolling + drag + m a) r / ratio (gearbox losses neglected); 0 at a standstill or in neutral."""
    if gear <= 0 or gear >= ratios.size or w <= 0.0:
        return 0.0
    ratio = ratios[gear]
    if ratio <= 0.0:
        return 0.0
    v = w / ratio * road[R_WHEEL]
    force = road[R_ROLL] + road[R_DRAG] * v * v + road[R_MASS] * accel_mps2
    return force * road[R_WHEEL] / ratio


@_njit
def switch(state, out, par, h_on, h_off, off_ok, cost_j, dt, braking, standstill, ev_max_nm, reserve_nm):
    """The switching rule of the module docstring for one step: reads ``state``, writes the state after this
    step into ``out`` (both ST_SIZE floats), returns the engine state. ``h_on``/``h_off`` the two candidates'
    Hamiltonians (W; h_off unused when ``off_ok`` is false), ``cost_j`` the start cost C at this step's s,
    ``ev_max_nm`` the most shaft torque pure electric gives at this step, ``reserve_nm`` the stop reserve's
    torque (``reserve_torque_nm``)."""
    for i in range(ST_SIZE):
        out[i] = state[i]
    was_on = state[ST_ON] != 0.0
    run_s = state[ST_RUN_S]
    acc = state[ST_ACC_J]
    if par[P_HAS_START] == 0.0:  # no start model: the rule's own choice
        want = not (off_ok and h_on > h_off)
    elif was_on:
        if not off_ok or run_s < par[P_MIN_ON_S] - MIN_TIME_TOLERANCE_S:
            want = True
            acc = 0.0
        elif standstill and par[P_STOP_AT_STANDSTILL] != 0.0:
            want = False  # standing: the engine only burns idle fuel until the next start
        elif (not standstill and (par[P_HEADROOM] > 0.0 or par[P_RESERVE_ACCEL] > 0.0)
              and ev_max_nm < (1.0 + par[P_HEADROOM]) * reserve_nm):
            want = True  # a stop here would likely be followed by a forced start inside min_off_s
            acc = 0.0
        else:
            gain = h_on - h_off
            acc = acc + gain * dt if gain > 0.0 else 0.0
            # braking at a speed pure electric cannot hold (the engine is needed again when the braking ends):
            # the cruise factor
            cruise_risk = braking and par[P_BRAKING_CRUISE] != 0.0 and ev_max_nm < reserve_nm
            factor = par[P_BRAKING_FACTOR] if braking and not cruise_risk else par[P_STOP_FACTOR]
            want = not acc >= factor * cost_j
    else:
        if not off_ok:
            want = True
            if run_s < par[P_MIN_OFF_S] - MIN_TIME_TOLERANCE_S:
                out[ST_FORCED] += 1.0  # demand beyond pure electric inside min_off_s
        elif run_s < par[P_MIN_OFF_S] - MIN_TIME_TOLERANCE_S:
            want = False
            acc = 0.0
        else:
            gain = h_off - h_on
            acc = acc + gain * dt if gain > 0.0 else 0.0
            amortised = par[P_AMORTISED_START] > 0.0 and gain * state[ST_RUN_ON_S] >= par[P_AMORTISED_START] * cost_j
            want = acc >= par[P_START_FACTOR] * cost_j or amortised
    if want != was_on:
        if math.isfinite(run_s):  # the expected run lengths: moving averages of the runs so far
            j = ST_RUN_ON_S if was_on else ST_RUN_OFF_S
            out[j] += par[P_RUN_WEIGHT] * (run_s - out[j])
        if want:
            out[ST_STARTS] += 1.0
        out[ST_ON] = 1.0 if want else 0.0
        run_s = 0.0
        acc = 0.0
    out[ST_RUN_S] = run_s + dt
    out[ST_ACC_J] = acc
    return want


@_njit
def governed_step(nodes, fuel_pieces, electric_pieces, fuel_c0_idle, k, w, gear, t_dem, s, p_lo_w, p_hi_w, p_aux_w,
                  ocv_v, r_ohm, battery_losses, max_iv, limits, dt, state, out, par, road, ratios):
    """One governed decision: the rule's candidates at s (``rule.prepare_one``, ``rule.decide_step`` with and
    without engine stop), their Hamiltonians (``rule.eq27_hamiltonian``), then ``switch``. Returns the split of
    the chosen engine state as ``rule.decide_one`` does (engine_on, T_i, T_e, T_brake, P_batt fit, machine min,
    machine max, engine max torque); the state after the step goes to ``out``."""
    fuel, elec, prep, iv, n_iv, ti_max, m_lo, m_hi, m_lo_raw, m_hi_raw, t_eng_raw = rule.prepare_one(
        nodes, fuel_pieces, electric_pieces, fuel_c0_idle, k, w, gear, t_dem, p_lo_w, p_hi_w, p_aux_w, max_iv, limits)
    traction = prep[rule.PREP_TRACTION] != 0.0
    standstill = prep[rule.PREP_STANDSTILL] != 0.0
    if traction:
        # the engine-on candidate: the rule with the engine always on (Eq. 28 on the intervals)
        _, ti_on, te_on, tb_on, p_on = rule.decide_step(k, t_dem, ti_max, fuel, elec, p_aux_w, ocv_v, r_ohm, prep,
                                                        iv, n_iv, s, False, battery_losses)
        h_on = rule.eq27_hamiltonian(rule.max_of_pieces_at(fuel, ti_on), p_on, s, ocv_v, r_ohm, battery_losses)
        off_ok = prep[rule.PREP_OFF_OK] != 0.0
        te_off, tb_off, p_off = prep[rule.PREP_TE_OFF], 0.0, prep[rule.PREP_P_OFF]
    else:  # braking or standstill: the same split either way, the engine on costs its zero-torque fuel
        te_on = te_off = prep[rule.PREP_TE_BRAKE]
        tb_on = tb_off = np.minimum(t_dem - k * te_on, 0.0)
        p_on = p_off = prep[rule.PREP_P_BRAKE]
        ti_on = 0.0
        h_on = rule.eq27_hamiltonian(prep[rule.PREP_A0], p_on, s, ocv_v, r_ohm, battery_losses)
        off_ok = True
    h_off = rule.eq27_hamiltonian(0.0, p_off, s, ocv_v, r_ohm, battery_losses)
    cost = par[P_START_FUEL_J] + s * par[P_START_ELECTRIC_J]
    _, e_hi = rule.machine_torque_window(elec, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w)
    ev_max = k * np.maximum(e_hi, 0.0)
    reserve = 0.0
    if par[P_HEADROOM] > 0.0 or par[P_RESERVE_ACCEL] > 0.0 or (par[P_BRAKING_CRUISE] != 0.0 and t_dem < 0.0):
        reserve = reserve_torque_nm(road, ratios, w, gear, par[P_RESERVE_ACCEL])
    on = switch(state, out, par, h_on, h_off, off_ok, cost, dt, t_dem < 0.0, standstill, ev_max, reserve)
    if on:
        return True, ti_on, te_on, tb_on, p_on, m_lo_raw, m_hi_raw, t_eng_raw
    return False, 0.0, te_off, tb_off, p_off, m_lo_raw, m_hi_raw, t_eng_raw


class StartGovernor:
    """Engine-state memory and the switching rule of the module docstring (one per EMS run).

    ``decide`` gives the governed split of one step and keeps the state it leads to pending until ``accept``
    (so the caller may decide the same step again, e.g. with a tighter battery window); ``commit`` records a
    step decided without the governor (fallback, plan, governor off)."""

    def __init__(self, vehicle: Vehicle, pmp_rule: ScalarPmpRule) -> None:
        self.vehicle = vehicle
        self.rule = pmp_rule
        self.start = vehicle.engine.start
        self.lhv = float(vehicle.engine.fuel_lhv_j_per_g)
        b, tr = vehicle.body, vehicle.transmission
        self._road = np.array([b.mass_kg, b.mass_kg * b.gravity_mps2 * b.rolling_resistance_coeff,
                               0.5 * b.air_density_kg_m3 * b.frontal_area_m2 * b.drag_coefficient, b.wheel_radius_m])
        self._ratios = np.ascontiguousarray(np.concatenate([[0.0], np.asarray(tr.gear_ratios, dtype=float)]))
        self._par = np.zeros(PAR_SIZE)
        st = self.start
        if st is not None:
            self._par[P_HAS_START] = 1.0
            self._par[P_START_FUEL_J] = self.lhv * st.fuel_g
            self._par[P_START_ELECTRIC_J] = st.electric_energy_j
            self._par[P_MIN_ON_S], self._par[P_MIN_OFF_S] = st.min_on_s, st.min_off_s
        self._state = np.zeros(ST_SIZE)
        self._out = np.zeros(ST_SIZE)
        self.reset()

    def configure(self, start_factor: float, stop_factor: float, braking_stop_factor: float,
                  stop_at_standstill: bool, stop_headroom: float, stop_reserve_accel_mps2: float,
                  amortised_start_factor: float, run_prior_s: float, run_weight: float,
                  braking_cruise_check: bool = False) -> None:
        """The switching rule's parameters (the EMS passes its own: ``adaptive.PARAMETERS``, docs/ONLINE_EMS.md)."""
        p = self._par
        p[P_START_FACTOR], p[P_STOP_FACTOR], p[P_BRAKING_FACTOR] = start_factor, stop_factor, braking_stop_factor
        p[P_STOP_AT_STANDSTILL] = 1.0 if stop_at_standstill else 0.0
        p[P_HEADROOM], p[P_RESERVE_ACCEL] = stop_headroom, stop_reserve_accel_mps2
        p[P_AMORTISED_START], p[P_RUN_PRIOR_S], p[P_RUN_WEIGHT] = amortised_start_factor, run_prior_s, run_weight
        p[P_BRAKING_CRUISE] = 1.0 if braking_cruise_check else 0.0

    def reset(self) -> None:
        self._state[:] = 0.0
        self._state[ST_RUN_S] = math.inf  # the off-run before the first start is exempt
        self._state[ST_RUN_ON_S] = self._state[ST_RUN_OFF_S] = self._par[P_RUN_PRIOR_S]
        self._out[:] = self._state

    # -- the state ---------------------------------------------------------------------------------

    @property
    def engine_on(self) -> bool:
        return bool(self._state[ST_ON])

    @property
    def run_s(self) -> float:
        """Time in the present engine state, s (inf before the first start)."""
        return float(self._state[ST_RUN_S])

    @property
    def acc_j(self) -> float:
        return float(self._state[ST_ACC_J])

    @property
    def starts(self) -> int:
        return int(self._state[ST_STARTS])

    @property
    def forced_breaches(self) -> int:
        """Starts inside ``min_off_s`` because pure electric could not meet the demand."""
        return int(self._state[ST_FORCED])

    def set_state(self, engine_on: bool, run_s: float, acc_j: float = 0.0) -> None:
        """Put the memory in a given state (tests, or an EMS taking over a running engine)."""
        self._state[ST_ON], self._state[ST_RUN_S], self._state[ST_ACC_J] = float(engine_on), run_s, acc_j

    def start_cost_j(self, s: float) -> float:
        st = self.start
        return 0.0 if st is None else self.lhv * st.fuel_g + s * st.electric_energy_j

    def idle_fuel_w(self, w: float) -> float:
        """Fuel power of the engine on at zero torque at shaft speed ``w`` (at least idle speed), W."""
        eng = self.vehicle.engine
        return float(eng.fuel_rate_gps(max(w, eng.idle_speed_radps), 0.0)) * self.lhv

    def road_load_nm(self, w: float, gear: int, accel_mps2: float = 0.0) -> float:
        """Shaft torque that holds the present speed (accelerating at ``accel_mps2``) in ``gear`` at shaft speed
        ``w`` (``reserve_torque_nm``)."""
        return float(reserve_torque_nm(self._road, self._ratios, float(w), int(gear), float(accel_mps2)))

    # -- decisions ---------------------------------------------------------------------------------

    def decide(self, w: float, t: float, gear: int, s: float, window: tuple[float, float],
               dt: float) -> OneStepDecision:
        """The governed split of this step (``governed_step``); the state it leads to is pending (``accept``)."""
        r = self.rule
        on, ti, te, tb, p, m_lo_raw, m_hi_raw, t_eng_raw = governed_step(
            r.speeds_radps, r.fuel_pieces, r.electric_pieces, r.fuel_c0_idle, r.k, w, gear, t, s, window[0],
            window[1], r.p_aux, r.ocv_v, r.r_ohm, False, r.max_intervals, r._limit_tables, dt, self._state,
            self._out, self._par, self._road, self._ratios)
        return OneStepDecision(on, ti, te, tb, p, m_lo_raw, m_hi_raw, t_eng_raw)

    def accept(self) -> None:
        """Make the state of the last ``decide`` the present one."""
        self._state, self._out = self._out, self._state

    def decide_switch(self, h_on: float, h_off: float, off_ok: bool, s: float, dt: float, braking: bool = False,
                      standstill: bool = False, ev_max_nm: float = math.inf, reserve_nm: float = 0.0) -> bool:
        """``switch`` on given Hamiltonians (W), e.g. ``rule: map``'s map-exact ones, from the present state; the
        state it leads to is pending (``accept``), as after ``decide`` (whose pending state it replaces)."""
        return bool(switch(self._state, self._out, self._par, float(h_on), float(h_off), bool(off_ok),
                           self.start_cost_j(s), float(dt), bool(braking), bool(standstill), float(ev_max_nm),
                           float(reserve_nm)))

    def switch_step(self, h_on: float, h_off: float, off_ok: bool, s: float, dt: float, braking: bool = False,
                    standstill: bool = False, ev_max_nm: float = math.inf, reserve_nm: float = 0.0) -> bool:
        """``decide_switch`` accepted at once: the rule alone, for tests and tools."""
        on = self.decide_switch(h_on, h_off, off_ok, s, dt, braking, standstill, ev_max_nm, reserve_nm)
        self.accept()
        return on

    def override(self, on: bool, dt: float) -> None:
        """Make the pending state the one that ``on`` leads to from the present state: a decision made outside the
        switching rule (``stop_policy.StopPolicy``), in place of the last ``decide`` / ``decide_switch``. The start
        count and the run timer follow; the accumulator is cleared; the run-length averages are left as they are."""
        st, out = self._state, self._out
        out[:] = st
        run_s = st[ST_RUN_S]
        if bool(on) != bool(st[ST_ON]):
            if on:
                out[ST_STARTS] += 1.0
            out[ST_ON] = 1.0 if on else 0.0
            run_s = 0.0
        out[ST_RUN_S] = (run_s if math.isfinite(run_s) else 1e9) + dt
        out[ST_ACC_J] = 0.0

    def commit(self, on: bool, dt: float) -> None:
        """Record this step's engine state (decisions made without the governor: fallback, plan)."""
        st = self._state
        if bool(on) != bool(st[ST_ON]):
            if math.isfinite(st[ST_RUN_S]):  # the run that ends, into its moving average (as ``switch``)
                j = ST_RUN_ON_S if st[ST_ON] else ST_RUN_OFF_S
                st[j] += self._par[P_RUN_WEIGHT] * (st[ST_RUN_S] - st[j])
            if on:
                st[ST_STARTS] += 1.0
            st[ST_ON] = 1.0 if on else 0.0
            st[ST_RUN_S] = 0.0
            st[ST_ACC_J] = 0.0
        st[ST_RUN_S] += dt
