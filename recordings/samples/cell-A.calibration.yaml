# resotherm calibration f2b2fabeea154c96
calibration_version: 1
created_at: '2026-12-17T08:58:34+00:00'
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
    - - 18.4125
      - 137.9785
      - 1610.7586
      - 270.1713
      - 358.3884
      - 1013.1518
    - - 5000.0
      - 2.5718
      - 490.1218
      - 7.2282
      - 261.4847
      - 683.8952
    - - 400.5527
      - 3.0125
      - 50.5877
      - 38.1846
      - 49.4187
      - 216.6115
    - - 36.3459
      - 22.1398
      - 46.9001
      - 2.0871
      - 5.4268
      - 208.9126
    - - 6.4258
      - 10.4573
      - 8.1759
      - 4.7075
      - 237.8949
      - 1175.8414
    - - 1.0965
      - 2.2342
      - 5.4351
      - 42.1235
      - 729.7627
      - 4999.9347
    k_w2_W_per_K: 90.1245
    k_wg: 0.0001
    k_amb_per_s: 6.35566e-06
    sensor_tau_s: 3.7631
    sensor_flow_exponent: 0.3464
    map_speed_range_rpm: &id002
    - 999.8
    - 2800.2
    map_load_range_bar: &id003
    - 3.684
    - 16.447
    model_u_K: 0.839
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
    sensor_tau_s: 3.7631
    sensor_flow_exponent: 0.3464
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
    value: 90.12449606623498
    unit: W/K/(kg/s)^0.8
    relative_std: 0.19141679969333655
    max_abs_correlation: 0.9315619782878453
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 0.00010000025033983712
    unit: 1/s/(kg/s)^0.8
    relative_std: 1354.779607895617
    max_abs_correlation: 0.6463770220556881
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 6.355663611583932e-06
    unit: 1/s
    relative_std: 1368.9012631390958
    max_abs_correlation: 0.6351245739338921
    bounds:
    - 1.0e-06
    - 0.1
  tau_s:
    value: 3.763085442194072
    unit: s (at 0.05 kg/s)
    relative_std: 0.02927565294747148
    max_abs_correlation: 0.8627323344721998
    bounds:
    - 0.1
    - 60.0
  tau_flow_exponent:
    value: 0.34643825874194
    unit: '-'
    relative_std: 0.07982742962078306
    max_abs_correlation: 0.8627323344722763
    bounds:
    - 0.0
    - 1.5
  fit:
    residual_rms_K: 0.8389323728994466
    samples: 92
    steady_windows_step1: 1
    evaluations: 94
    status: '`ftol` termination condition is satisfied.'
    seconds: 23.62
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
id: f2b2fabeea154c96
