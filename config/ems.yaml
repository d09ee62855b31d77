# Parameters of the EMS node (hev_ems_ros/ros/ems_node.py; OnlineEms.PARAMETERS, docs/ONLINE_EMS.md),
# at their defaults. hev-ems-node --ros-args --params-file config/ems.yaml
# (written by tools/make_config.py)
hev_ems:
  ros__parameters:
    use_sim_time: false
    # vehicle: built-in name or YAML file (read-only)
    vehicle: default
    # strategy class module:Class with OnlineEms's interface ('' = OnlineEms; read-only)
    core_class: ''
    # online strategy: adaptive (s adapted to the SoE), fixed (constant s) or plan (follows an offline plan)
    strategy: adaptive
    # publish /diagnostics every this many demands (and on a status change) [1, 1000000]
    diagnostics_period_steps: 100
    # SoE the adaptation holds; 0: the SoE at reset (the run's start) [0.0, 1.0]
    soe_target: 0.0
    # nominal equivalence factor; 0: derived from the vehicle (charge-sustaining s of synthetic stop-and-go trips) [0.0, 100.0]
    s0: 0.0
    # equivalence factor of strategy fixed; 0: s0 [0.0, 100.0]
    s_fixed: 0.0
    # closed-loop time constant of the proportional SoE feedback, s (Kp(v) = E_max / (G(v) tau), G = -dP_batt/ds of synthetic trips) [1.0, 1000000.0]
    time_constant_s: 40.0
    # integral time T_i of the SoE feedback, s (Ki = Kp(v) / T_i); 0: no integral [0.0, 10000000.0]
    integral_time_s: 10000.0
    # schedule the gain on the vehicle speed, Kp(v) = E_max / (G(v) tau) (false: one gain from the trips' mean G; the default since issue 11's family tuning, docs/ONLINE_EMS.md)
    gain_schedule: false
    # schedule the gain on the vehicle speed while the start governor decides the engine state (a start model, engine_onoff and start_governor), whatever gain_schedule says (false: gain_schedule applies; docs/ONLINE_EMS.md, Engine starts)
    governed_gain_schedule: true
    # lowest G(v) used for the gain, relative to the trips' mean G (caps Kp(v) at 1 / this times the nominal gain) [0.01, 1.0]
    gain_floor_rel: 0.25
    # lower bound of the adapted s, relative to s0 [0.0, 1.0]
    s_min_rel: 0.7
    # upper bound of the adapted s, relative to s0 [1.0, 10.0]
    s_max_rel: 1.5
    # width of the SoE guard band inside each SoE limit [0.0, 0.5]
    guard_band_soe: 0.05
    # s is multiplied by (1 + gain x^2) at depth x in [0, 1] of the lower band (divided near the upper limit) [0.0, 100.0]
    guard_gain: 1.0
    # lower the SoE target by this times the SoE a stop from the current vehicle speed would regain (0: constant target) [0.0, 3.0]
    regen_anticipation: 0.65
    # fraction of the plant's battery power limits kept free [0.0, 0.5]
    battery_margin: 0.03
    # fallback: charging power at a full-band SoE deficit, as a fraction of the battery's charge power limit [0.0, 1.0]
    fallback_charge_rel: 0.1
    # allow the engine to stop (false: always on, the paper's case 1)
    engine_onoff: true
    # with the vehicle's start model: switch the engine by the start cost and keep the min on/off times (start_governor.py; false: the plain PMP rule)
    start_governor: true
    # time_constant_s while the start governor decides the engine state (a start model, engine_onoff and start_governor); 0: time_constant_s [0.0, 1000000.0]
    governed_time_constant_s: 120.0
    # start when the Hamiltonian lost by staying off, accumulated, reaches this times the start cost H_f fuel_g + s electric_energy_j [0.0, 100.0]
    start_cost_factor: 0.5
    # stop when the Hamiltonian lost by staying on, accumulated, reaches this times the start cost [0.0, 100.0]
    stop_cost_factor: 0.75
    # stop_cost_factor while the vehicle brakes (a braking phase usually leads to low demand or a stop) [0.0, 100.0]
    braking_stop_cost_factor: 0.25
    # no stop while braking at a speed whose road load (at stop_reserve_accel_mps2) pure electric cannot give at this step (machine and battery limits): the engine would be forced on when the braking ends
    braking_stop_needs_cruise: true
    # no stop while pure electric (machine and battery limits) gives less than (1 + this) times the shaft torque that holds the current speed (accelerating at stop_reserve_accel_mps2; both 0: no such check) [0.0, 100.0]
    stop_headroom: 0.0
    # no stop while pure electric gives less than (1 + stop_headroom) times the shaft torque that holds the current speed while accelerating at this, m/s^2 (0 with stop_headroom 0: no such check) [0.0, 5.0]
    stop_reserve_accel_mps2: 0.0
    # also start when the present Hamiltonian advantage of the engine on times the expected on-run length (the moving average of the on-runs so far) reaches this times the start cost (0: off) [0.0, 100.0]
    amortised_start_factor: 2.0
    # expected on and off run length before the first runs, s [0.0, 10000.0]
    expected_run_prior_s: 10.0
    # weight of each new run in the moving average of the run lengths [0.0, 1.0]
    expected_run_weight: 0.25
    # stop the engine as soon as the vehicle stands (min on time kept), not after the accumulated idle fuel reaches the start cost
    stop_at_standstill: true
    # decision rule at the adapted s: analytical (Eq. 28 with the T_lim thresholds on the convex model, the paper's) or map (the same Hamiltonian minimised on the true maps, the ecms method one step at a time; slower)
    rule: analytical
    # who decides engine stops above sdp_min_speed_kmh with rule map and the start governor: governor (its stop_cost_factor rule) or sdp (a stochastic DP learned from the EMS's own runs on fixed learning trips, stop_policy.py; about 2 s more to build the EMS or change a parameter; not the default, docs/ONLINE_EMS.md)
    stop_policy: governor
    # stop_policy sdp: the start cost in its value iteration, times the start cost H_f fuel_g + s electric_energy_j [0.0, 100.0]
    sdp_start_cost_factor: 3.0
    # stop_policy sdp: it decides stops above this vehicle speed only, km/h [0.0, 300.0]
    sdp_min_speed_kmh: 50.0
