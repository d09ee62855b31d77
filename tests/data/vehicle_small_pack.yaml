# Reproducer of issue 9, item 1: a compact P2-like car whose machine regenerates more than its small
# pack accepts. 95 kW engine, 30 kW machine on the engine shaft, 1.9 kWh Li-ion pack whose charge
# power is capped by a low module voltage limit (3.97 V per cell): at SoE 0.5 the pack accepts about
# 19 kW, at SoE 0.6 about 12 kW, less than the machine's ~28 kW of electric regeneration.
format: hev-ems/vehicle-1
name: small_pack_p2
description: "issue-9 reproducer: 95 kW engine, 30 kW machine, 1.9 kWh Li-ion pack with a low module voltage limit"

body:
  mass_kg: 1400
  wheel_radius_m: 0.31
  drag_coefficient: 0.29
  frontal_area_m2: 2.25

transmission:
  gear_ratios: [13.776, 7.749, 5.248, 3.977, 3.239]
  nominal_efficiency: 0.95

engine:
  model: willans
  displacement_l: 1.84                  # same bmep as the default engine: ~95 kW
  cylinders: 4
  fuel_lhv_j_per_g: 42600
  fuel_density_g_per_l: 745
  idle_speed_rpm: 800
  max_speed_rpm: 6000

electric_machine:
  model: pm_losses
  max_power_kw: 30
  base_speed_rpm: 940                   # -> 305 N m constant torque
  speed_ratio_to_engine: 1.0
  max_speed_rpm: 6500

battery:
  model: li_ion_cell
  cells_in_series_per_module: 12
  modules_in_series: 8
  capacity_ah: 5.5                      # 96 cells x 5.5 Ah x ~3.7 V: 1.9 kWh
  cell_r_dis_ohm: 0.0035                # a high-energy rather than a power cell
  cell_r_chg_ohm: 0.0040
  module_voltage_limits_v: [36.0, 47.6] # 3.97 V per cell at the top
  soe_limits: [0.30, 0.75]

accessories:
  electrical_load_w: 300
