# resotherm pipeline (version 1): stages, their inputs, parameters (units in the names), output files.
# `resotherm validate` checks it; `resotherm run --set stage.param=value` overrides a parameter.
version: 1

stages:
  cycle_metrics:                 # per block, in the single pass over the recording
    function: cycle_metrics
    inputs:
      batch: recording.pressure
      engine: recording.engine
    params:
      smoothing_deg: 1.0         # moving average before pmax
      bdc_deg: -180.0            # intake BDC, the pegging reference angle
      bdc_window_deg: 10.0
      polytropic_exponent: 1.36  # compression polytrope (pegging without CAN)
      polytropic_window_deg: [-100.0, -60.0]

  pegging:                       # absolute pressure reference per block
    function: pegging
    inputs:
      cycles: cycle_metrics.cycles
      can: recording.can
      info: recording.info
    params:
      reference: auto            # intake when CAN has intake pressure, else polytropic

  resonance:                     # per block: candidate lines of the chamber, per slice, quality, excitation
    function: resonance
    inputs:
      batch: recording.pressure
      engine: recording.engine
    params:                              # every default follows from the engine metadata (no Hz here)
      k_b_range: [1.8412, 2.6]           # effective (1,0) k_b: a flat chamber's root up to a deep bowl's
      gas_temperature_range_K: [400.0, 2300.0]  # admissible mean gas temperature in the window
      piston_travel: 0.5                 # the window starts at half the stroke from TDC (the bowl's effect fades)
      evo_margin_deg: 10.0               # ... and ends this far before the metadata's EVO
      slice_periods: 6.0                 # slice: periods of the band's lowest frequency (a duration)
      hop_fraction: 0.25
      candidates: 6                      # strongest lines kept per cycle; trapped_mass says which is the mode
      highpass_order: 4
      # window_deg, reference_window_deg, band_Hz: set them to override what the engine gives

  trapped_mass:                  # which line is the mode, eq. 1 per slice after pegging, the compression bracket
    function: trapped_mass
    inputs:
      resonance: resonance.resonance
      cycles: pegging.cycles
      can: recording.can
      info: recording.info
      engine: recording.engine
    params:
      k_b_factor: 1.0                    # uncalibrated until resotherm calibrate
      lambda_default: 1.6
      min_excitation_ratio: 1.5          # energy at the line, expansion over compression (a real (1,0): 2-7)
      min_slice_share: 0.25              # the line in a quarter of the window's slices
      family_cycles: 250.0               # the mode family is pooled over the cylinder's recent cycles (forgetting 1 - 1/250)
      family_tolerance: 0.10             # a line is the family's (1,0) or (2,0) within 10 % of its k_eff
      window_tolerance: 0.05             # the window: where the members keep the family's k_eff, flat as the gas cools
      window_cycles: 1000.0              # ... pooled by crank angle over the cylinder's recent cycles (forgetting 1 - 1/1000)
      intake_heating_K: [-10.0, 100.0]   # gas at IVC against the CAN intake temperature
      intake_temperature_range_K: [275.0, 450.0]  # ... without CAN

  expansion:                     # per block: raw pressure in 1 deg bins where eq. 2 and 3 are used
    function: expansion
    inputs:
      batch: recording.pressure
      engine: recording.engine
    params:
      fit_span_deg: 50.0                 # polytropic fit over the 50 deg before EVO, valves closed (eq. 3)
      exhaust_window_deg: [250.0, 300.0] # cylinder outlet (eq. 3)
      bin_deg: 1.0

  sensor_mass:                   # the paper's cross-check: MAF + lambda, blind to EGR; and mass_ref_kg, the best reference
    function: sensor_mass
    inputs:
      cycles: pegging.cycles
      can: recording.can
      engine: recording.engine
    params:                              # accuracy classes: bounds of uniform distributions (u = bound / sqrt 3)
      lab_air_class: 0.01                # laboratory air-flow meter (0x304), of reading
      lab_fuel_class: 0.005              # fuel-mass meter (0x304), of reading
      hot_film_class: 0.05               # hot film + lambda, per engine (ageing not included)

  speed_density:                 # the other comparator: VE(n, p_int) rho_int V_d, VE identified by calibrate
    function: speed_density
    inputs:
      cycles: pegging.cycles
      can: recording.can
      engine: recording.engine
    params:
      ve_coefficients: []                # set by resotherm calibrate

  filtered_mass:                 # outliers (eq. 16-17) and the IIR filter (eq. 18-19)
    function: filtered_mass
    inputs:
      mass: trapped_mass.mass
      cycles: pegging.cycles
      can: recording.can
      engine: recording.engine
    params:
      jump_sigmas: 5.0                   # a jump: 5 robust sigmas of the cylinder's own cycle-to-cycle scatter
      scatter_cycles: 25
      median_cycles: 9
      ve_range: [0.5, 1.4]
      unfired_imep_fraction: 0.25        # the cycle after one below a quarter of its IMEP is not tested for a jump

  temperatures:                  # eq. 2, eq. 3, and the first law after EVO (the outlet temperature)
    function: temperatures
    inputs:
      bins: expansion.bins
      cycles: pegging.cycles
      mass: filtered_mass.mass
      resonance: trapped_mass.mass       # lambda per cycle (c_p)
      engine: recording.engine
      can: recording.can                 # the coolant: the chamber's wall
    params:
      R_J_per_kg_K: 286.0
      exhaust_stroke: first_law          # or eq3: the paper's polytrope carried into the exhaust stroke
      wall_above_coolant_K: 90.0         # the chamber's wall after EVO over the coolant (an assumption, Heywood 12.1)
      wall_K: 450.0                      # ... without a coolant signal
      heat_loss_u_rel: 0.4               # h after EVO, relative standard uncertainty (Woschni's gas-exchange ratio: assumed)
      heat_transfer_cycles: 500.0        # the engine's heat-transfer level, read from the closed expansion, pooled per
                                         # cylinder (forgetting 1 - 1/500); heat_transfer_scale: a number fixes it
                                         # after EVO, S_p in Hohenberg's h times Woschni's 6.18 / 2.28
                                         # (gas_exchange_velocity_ratio)

  residual_gas:                  # the gas the previous exhaust stroke left: p V / (R T) at EVC
    function: residual_gas
    inputs:
      bins: expansion.bins
      cycles: pegging.cycles
      temperatures: temperatures.temperatures

  egr:                           # in-cylinder EGR: resonance mass less metered air, fuel and residual (lab meters only)
    function: egr
    inputs:
      mass: trapped_mass.mass
      filtered: filtered_mass.mass
      sensor: sensor_mass.mass
      residual: residual_gas.residual

  cycle_table:
    function: cycle_table
    inputs:
      cycles: pegging.cycles
      mass: trapped_mass.mass
      filtered: filtered_mass.mass
      temperatures: temperatures.temperatures
      sensor: sensor_mass.mass
      speed_density: speed_density.mass
      residual: residual_gas.residual
      egr: egr.egr

  steady_windows:
    function: steady_windows
    inputs:
      automation: recording.automation
      metadata: recording.metadata
      info: recording.info

  exhaust_flow:                  # per-cycle masses and outlet temperatures onto the time grid, with the CAN signals
    function: exhaust_flow
    inputs:
      cycles: cycle_table.cycles
      can: recording.can
      engine: recording.engine
    params:
      grid_hz: 10.0
      residual: gas_law                  # the cycles' residual gas (residual_gas: p V / (R T) at EVC) stays in the cylinder
      outlet: massavg                    # the exhaust is driven by the outflow's mass-averaged temperature (window: 250-300 deg)

  thermal_model:                 # eq. 9-12: runners, manifold wall, manifold gas; the thermocouple through its probe's physics
    function: thermal_model
    inputs:
      series: exhaust_flow.series
      metadata: recording.metadata       # the probe sheet (contract 1.2, metadata probes)
      engine: recording.engine
    params:                              # uncalibrated: pipe-flow estimates; resotherm calibrate sets them
      k_w1_W_per_K: 74.0
      k_w2_W_per_K: 55.0
      k_wg: 0.037
      k_amb_per_s: 6.7e-4
      probe_model: physical              # film, radiation, conduction to the boss, a lag that follows the flow; first_order: eq. 13
      wire_u_rel: 0.0043                 # the wire's own tolerance and ageing, of degC (IEC 60584-1 class 2 as a uniform bound)
      sensor_tau_s: 3.1                  # eq. 13 (probe_model: first_order)
      thermocouple_u_rel: 0.03           # eq. 13 only: the thermocouple against the gas, of its degC reading (assumed)
      adaptation: none                   # or ekf: follow a slow factor on k_w1 k_corr against the thermocouple

  lut_baseline:                  # eq. 15 and its adaptation (sigma): the conventional model
    function: lut_baseline
    inputs:
      series: exhaust_flow.series
    params:
      sigma: 0.995
      event_s: 1.0

  turbine_table:
    function: turbine_table
    inputs:
      series: exhaust_flow.series
      model: thermal_model.model
      lut: lut_baseline.lut

  points:                        # Table 3 and the transient criteria
    function: points
    inputs:
      temperatures: turbine_table.temperatures
      windows: steady_windows.windows

  thermocouple_check:            # drift or failure of the turbine-inlet thermocouple
    function: thermocouple_check
    inputs:
      temperatures: turbine_table.temperatures

  trace_blocks:                  # per block, in the pass: the samples and spectrogram of a few cycles, for inspection
    function: trace_blocks
    inputs:
      batch: recording.pressure
      engine: recording.engine
    params:
      every_cycles: 250                  # one cycle in 250 per cylinder (resotherm run --rrd full: all)

  traces:                        # traces.rrd for the Rerun viewer
    function: traces
    inputs:
      cycles: cycle_table.cycles
      blocks: trace_blocks.blocks
      resonance: resonance.resonance
      temperatures: turbine_table.temperatures
      windows: steady_windows.windows
      info: recording.info
      engine: recording.engine

  mdf4_export:                   # results.mf4, only with resotherm run --export mdf4
    function: mdf4_export
    inputs:
      cycles: cycle_table.cycles
      temperatures: turbine_table.temperatures
      info: recording.info

  summary:
    function: summary
    inputs:
      cycles: cycle_table.cycles
      metadata: recording.metadata
      info: recording.info
      points: points.points
      errors: points.errors
      thermocouple: thermocouple_check.thermocouple
      temperatures: turbine_table.temperatures
      probe: thermal_model.probe

outputs:
  cycles.parquet: cycle_table.cycles
  summary.json: summary.summary
  windows.parquet: steady_windows.windows
  recording.json: steady_windows.recording
  temperatures.parquet: turbine_table.temperatures
  points.parquet: points.points
  points.csv: points.points
  traces.rrd: traces.rrd
  blocks.parquet: trace_blocks.blocks
  results.mf4: mdf4_export.mf4             # written with --export mdf4
