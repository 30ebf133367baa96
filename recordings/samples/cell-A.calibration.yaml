# resotherm calibration 176668799185b921
calibration_version: 1
created_at: '2026-12-17T09:04:33+00:00'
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
    - - 76.5532
      - 121.2283
      - 539.2447
      - 35.1988
      - 12.9274
      - 5.8637
    - - 442.766
      - 60.1819
      - 36.7005
      - 7.6575
      - 19.17
      - 13.9438
    - - 216.7266
      - 97.9097
      - 44.3655
      - 54.5415
      - 16.8226
      - 26.8316
    - - 12.4385
      - 224.3124
      - 31.5618
      - 21.0148
      - 52.567
      - 64.4251
    - - 7.5048
      - 68.4414
      - 50.8052
      - 64.4318
      - 80.3368
      - 112.2646
    - - 4.278
      - 16.4548
      - 67.4321
      - 138.2396
      - 164.2397
      - 195.3458
    k_w2_W_per_K: 98.31983
    k_wg: 0.1238975
    k_amb_per_s: 5.96162e-05
    sensor_tau_s: 3.4299
    sensor_flow_exponent: 0.8249
    map_speed_range_rpm: &id002
    - 999.9
    - 2800.0
    map_load_range_bar: &id003
    - -0.402
    - 16.43
    model_u_K: 1.5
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
    value: 98.31983305978378
    unit: W/K/(kg/s)^0.8
    relative_std: 0.2921205022024384
    max_abs_correlation: 0.9228306649477939
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 0.12389751888359186
    unit: 1/s/(kg/s)^0.8
    relative_std: 1.6276935685518994
    max_abs_correlation: 0.5988125616123131
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 5.9616204326043105e-05
    unit: 1/s
    relative_std: 121.86099395792633
    max_abs_correlation: 0.9110442417090959
    bounds:
    - 1.0e-06
    - 0.1
  tau_s:
    value: 3.429863128704241
    unit: s (at 0.05 kg/s)
    relative_std: 0.03574589536428519
    max_abs_correlation: 0.6233482653916691
    bounds:
    - 0.1
    - 60.0
  tau_flow_exponent:
    value: 0.8248858789606286
    unit: '-'
    relative_std: 0.07095721148389379
    max_abs_correlation: 0.9228699951141267
    bounds:
    - 0.0
    - 1.5
  fit:
    residual_rms_K: 1.5004749143456129
    samples: 142
    steady_windows_step1: 1
    evaluations: 39
    status: '`xtol` termination condition is satisfied.'
    seconds: 22.75
    recordings:
    - cal-steady-closed
    - cal-steps
    - cal-wltp-overrun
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
- recording: cal-wltp-overrun
  used: false
  why: EGR not closed
  sha256: ca03cc5ed58a7929f9c78d8bfc506548705228165cbe5c197f5708d835614419
id: 176668799185b921
