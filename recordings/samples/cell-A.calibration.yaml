# resotherm calibration d1380fc63070c431
calibration_version: 1
created_at: '2026-12-17T08:04:43+00:00'
tool_version: 0.1.0
engine_ids:
- cell-A
stage_params:
  trapped_mass:
    k_b_factor: 1.263218
    k_b_factor_u: 0.002749
    k_b_point_u: 0.001591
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
    - - 18.3945
      - 139.3305
      - 1562.579
      - 266.5278
      - 357.098
      - 1045.0446
    - - 5000.0
      - 2.6777
      - 494.6825
      - 7.259
      - 262.1949
      - 700.8967
    - - 418.6626
      - 3.0758
      - 50.8575
      - 37.0423
      - 53.0505
      - 215.091
    - - 40.6159
      - 23.9106
      - 46.8341
      - 2.0485
      - 5.1617
      - 186.5772
    - - 7.6172
      - 13.5495
      - 11.756
      - 7.3985
      - 227.6862
      - 997.755
    - - 1.3847
      - 3.6159
      - 10.3411
      - 76.0504
      - 965.8534
      - 4999.8509
    k_w2_W_per_K: 91.20507
    k_wg: 0.0001
    k_amb_per_s: 7.01661e-06
    sensor_tau_s: 3.7608
    sensor_flow_exponent: 0.3453
    map_speed_range_rpm: &id002
    - 1000.1
    - 1000.1
    map_load_range_bar: &id003
    - 3.702
    - 3.702
    model_u_K: 0.842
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
    sensor_tau_s: 3.7608
    sensor_flow_exponent: 0.3453
resonance:
  k_b_factor:
    value: 1.2632180825071229
    unit: '-'
    meaning: k_b = factor * 1.8412 (the (1,0) root)
  k_b_effective:
    value: 2.3258166458083616
    unit: '-'
  k_b_factor_u:
    value: 0.002749027927534683
    unit: '-'
    meaning: 'relative standard uncertainty of k_b_factor: the windows'' standard
      error and the reference''s class, combined in quadrature'
    scatter: 0.0007954644602443882
    reference: 0.0026314237284887697
    mass_exponent: 2.106467194109219
  k_b_point_u:
    value: 0.0015909289204887765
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
    residual_mad: 0.0059686146821871875
    window_ratio_std: 0.003361406410269026
    factor_window_std: 0.002009690180344959
    residual_share_median: 0.026473696149596746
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
    value: 91.20507375378176
    unit: W/K/(kg/s)^0.8
    relative_std: 0.19393741750586138
    max_abs_correlation: 0.9327291594924241
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 0.00010000024744744493
    unit: 1/s/(kg/s)^0.8
    relative_std: 1333.216119756178
    max_abs_correlation: 0.6383254406908067
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 7.016609297280568e-06
    unit: 1/s
    relative_std: 1231.0352394136326
    max_abs_correlation: 0.6306795896507326
    bounds:
    - 1.0e-06
    - 0.1
  tau_s:
    value: 3.760794443877023
    unit: s (at 0.05 kg/s)
    relative_std: 0.02953971497844101
    max_abs_correlation: 0.8646874316329146
    bounds:
    - 0.1
    - 60.0
  tau_flow_exponent:
    value: 0.34529041481781575
    unit: '-'
    relative_std: 0.08073034905062433
    max_abs_correlation: 0.8646874316326174
    bounds:
    - 0.0
    - 1.5
  fit:
    residual_rms_K: 0.8423825820637428
    samples: 92
    steady_windows_step1: 1
    evaluations: 67
    status: '`ftol` termination condition is satisfied.'
    seconds: 49.99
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
id: d1380fc63070c431
