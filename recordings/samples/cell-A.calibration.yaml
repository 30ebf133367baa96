# resotherm calibration a125a124c55afc27
calibration_version: 1
created_at: '2026-12-17T08:50:50+00:00'
tool_version: 0.1.0
engine_ids:
- cell-A
stage_params:
  trapped_mass:
    k_b_factor: 1.263563
    k_b_factor_u: 0.002731
    k_b_point_u: 0.00146
  summary:
    calibration_reference: lab
  thermal_model:
    speed_nodes_rpm:
    - 1000.0
    - 1500.0
    - 2000.0
    - 2500.0
    - 3000.0
    - 3500.0
    load_nodes_bar:
    - 0.0
    - 5.0
    - 10.0
    - 15.0
    - 20.0
    - 25.0
    k_w1_map_W_per_K: &id001
    - - 1.001
      - 1.0
      - 2.6278
      - 7.9421
      - 23.447
      - 67.4771
    - - 3.6808
      - 4.7276
      - 7.7864
      - 14.8251
      - 29.608
      - 59.6085
    - - 12.5751
      - 15.7377
      - 19.9075
      - 26.6538
      - 37.5282
      - 54.0049
    - - 38.0445
      - 40.7274
      - 42.5617
      - 44.4497
      - 47.2858
      - 50.9941
    - - 103.5005
      - 92.3304
      - 80.8032
      - 69.2565
      - 58.8103
      - 49.8804
    - - 267.0006
      - 199.1272
      - 146.323
      - 104.4758
      - 72.512
      - 49.59
    k_w2_W_per_K: 103.31525
    k_wg: 0.0001375
    k_amb_per_s: 0.0224498
    sensor_tau_s: 3.8054
    sensor_flow_exponent: 0.5352
    map_speed_range_rpm: &id002
    - 1000.1
    - 1000.1
    map_load_range_bar: &id003
    - 3.702
    - 3.702
    model_u_K: 3.203
    calibrated: true
  lut_baseline:
    speed_nodes_rpm:
    - 1000.0
    - 1500.0
    - 2000.0
    - 2500.0
    - 3000.0
    - 3500.0
    load_nodes_bar:
    - 0.0
    - 4.0
    - 8.0
    - 12.0
    - 16.0
    - 20.0
    - 24.0
    delta_T_K: &id004
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    - - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
      - 176.11
    sensor_tau_s: 3.8054
    sensor_flow_exponent: 0.5352
resonance:
  k_b_factor:
    value: 1.263562773207992
    unit: '-'
    meaning: k_b = factor * 1.8412 (the (1,0) root)
  k_b_effective:
    value: 2.3264512847363807
    unit: '-'
  k_b_factor_u:
    value: 0.0027307493132021346
    unit: '-'
    meaning: 'relative standard uncertainty of k_b_factor: the windows'' standard
      error and the reference''s class, combined in quadrature'
    scatter: 0.0007299325888107242
    reference: 0.0026313856097778606
    mass_exponent: 2.1064977087604024
  k_b_point_u:
    value: 0.0014598651776214484
    unit: '-'
    meaning: 'relative standard deviation of the factor between operating points (the
      steady windows): part of every cycle''s mass uncertainty'
  reference: metered air + fuel per cylinder and cycle from the laboratory air-flow
    and fuel-mass meters (0x304 TC_AirFuel, RefStatus valid), steady windows, EGR
    closed, with the residual gas the trace gives (the meters are blind to it)
  reference_source: lab
  reference_accuracy:
    classes:
      air: 0.01
      fuel: 0.005
    unit: relative to reading
    distribution: 'uniform within the class bound: u = bound / sqrt(3)'
    u_rel: 0.0055430077578621575
    u_rel_meaning: 'relative standard uncertainty of the reference mass (lab: air
      and fuel weighted by their shares of the mass)'
  fit:
    cycles: 241
    windows: 4
    residual_mad: 0.0059214997322859595
    window_ratio_std: 0.003083135694533269
    factor_window_std: 0.001844631292345135
    residual_share_median: 0.026940922485359987
  not_used:
    hot_film: 268
volumetric_efficiency:
  identified: false
  why: 4 steady windows with intake density, 5 needed
  unit: '-'
  speed_unit: krpm
  pressure_unit: bar
  reference: m_air / (rho_int V_d), hot-film air mass, EGR closed
thermal:
  identified: true
  model: first paper eq. 9-13, sign of eq. 4 corrected; k_corr load axis = IMEP (bar)
  k_w1_k_corr:
    unit: W/K/(kg/s)^0.8
    speed_nodes_rpm:
    - 1000.0
    - 1500.0
    - 2000.0
    - 2500.0
    - 3000.0
    - 3500.0
    load_nodes_bar:
    - 0.0
    - 5.0
    - 10.0
    - 15.0
    - 20.0
    - 25.0
    values: *id001
    note: only the product k_w1 k_corr(n, N) is identifiable; k_w1 alone is a normalisation
    supported_speed_rpm: *id002
    supported_load_bar: *id003
    outside: held at the edge of the supported range
  k_w2:
    value: 103.31525242983702
    unit: W/K/(kg/s)^0.8
    relative_std: 1.2205046577120626
    max_abs_correlation: 0.9931053628569301
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 0.00013749899913378062
    unit: 1/s/(kg/s)^0.8
    relative_std: 525.8773511428038
    max_abs_correlation: 0.6386109299388624
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 0.022449831651775613
    unit: 1/s
    relative_std: 0.6096361325300219
    max_abs_correlation: 0.5768397218019577
    bounds:
    - 1.0e-06
    - 0.1
  tau_s:
    value: 3.805386533323281
    unit: s (at 0.05 kg/s)
    relative_std: 0.038393695948323044
    max_abs_correlation: 0.8214567461764132
    bounds:
    - 0.1
    - 60.0
  tau_flow_exponent:
    value: 0.5351582937906905
    unit: '-'
    relative_std: 0.05768645579441703
    max_abs_correlation: 0.8214567462469184
    bounds:
    - 0.0
    - 1.5
  fit:
    residual_rms_K: 3.2032389337846316
    samples: 92
    steady_windows_step1: 1
    evaluations: 45
    status: '`ftol` termination condition is satisfied.'
    seconds: 26.57
    recordings:
    - cal-steady-closed
    - cal-steps
  lut:
    model: 'eq. 15: T_ti = T_int + Delta T(n, BMEP), nominal steady windows'
    unit: K
    windows: 1
    values: *id004
    residual_rms_K: 1.1368683772161603e-13
recordings:
- recording: cal-steady-closed
  used: true
  engine_id: cell-A
  windows: 4
  cycles: 509
  sha256: a157ef4e6ada1def585aa4dbc53a0991d02908c2ad7781386cb347ba516430df
- recording: cal-steps
  used: false
  why: no steady window
  sha256: 37b6c1f77a626596a25134cc1ffed5006c2e8bbbd7495223dbe8192f6e99b5c9
id: a125a124c55afc27
