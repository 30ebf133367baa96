# resotherm calibration 196829a5d0b59338
calibration_version: 2
created_at: '2026-12-25T04:32:37+00:00'
tool_version: 0.1.0
engine_ids:
- cell-A
stage_params:
  trapped_mass:
    k_b_factor: 1.273892
    k_b_factor_u: 0.002784
    k_b_point_u: 0.001823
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
    - - 9.4925
      - 165.1011
      - 21.255
      - 10.3215
      - 2.3176
      - 1.0
    - - 175.3915
      - 121.6583
      - 156.269
      - 171.778
      - 9.4166
      - 5.4617
    - - 112.017
      - 71.1502
      - 181.3124
      - 85.9079
      - 304.0546
      - 59.3725
    - - 28.9801
      - 197.4746
      - 144.4958
      - 170.6664
      - 86.8609
      - 241.0015
    - - 14.7391
      - 48.1765
      - 53.6306
      - 57.8472
      - 382.7719
      - 1237.9243
    - - 6.1238
      - 10.0702
      - 20.2658
      - 71.2707
      - 614.1385
      - 4999.9891
    k_w2_W_per_K: 80.87324
    k_wg: 5.9342447
    k_amb_per_s: 0.1
    map_speed_range_rpm: &id002
    - 999.9
    - 2800.0
    map_load_range_bar: &id003
    - -0.402
    - 16.434
    model_u_K: 0.63
    probe_model: physical
    calibrated: true
    probe:
      sheath_m: 0.0045
      immersion_m: 0.036
      pipe_id_m: 0.0518866
      emissivity: 0.72
      h_scale: 1.15
      capacity_factor: 0.60554
      root_link: 0.289706
      wall_loss_scale: 1.0
      sheath_k_W_per_m_K: 12.0
    probe_cov:
    - - 0.0009
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.025625
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.1225
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0081
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0625
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.002959
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0379678
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.49
    probe_sheet: &id004
      turbine_inlet_sheath_mm: 4.5
      turbine_inlet_immersion_mm: 36.0
      turbine_inlet_junction: exposed
      turbine_inlet_sheath_material: ss310
      turbine_inlet_boss_length_mm: 35.0
      runner_sheath_mm: 1.0
      runner_junction: grounded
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
    delta_T_K: &id005
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
    - - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
      - 171.465
resonance:
  k_b_factor:
    value: 1.27389212155875
    unit: '-'
    meaning: k_b = factor * 1.8412 (the (1,0) root)
  k_b_effective:
    value: 2.3454695133916146
    unit: '-'
  k_b_factor_u:
    value: 0.002783532753428985
    unit: '-'
    meaning: 'relative standard uncertainty of k_b_factor: the windows'' standard
      error and the reference''s class, combined in quadrature'
    scatter: 0.000911391099913742
    reference: 0.0026300990195066735
    mass_exponent: 2.1075281640543926
  k_b_point_u:
    value: 0.001822782199827484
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
    cycles: 259
    windows: 4
    residual_mad: 0.006837945093887778
    window_ratio_std: 0.003852938050871038
    factor_window_std: 0.002322027883677759
    residual_share_median: 0.031440074527978625
  not_used:
    hot_film: 274
volumetric_efficiency:
  identified: false
  why: 4 steady windows with intake density, 5 needed
  unit: '-'
  speed_unit: krpm
  pressure_unit: bar
  reference: m_air / (rho_int V_d), hot-film air mass, EGR closed
thermal:
  identified: true
  model: 'first paper eq. 9-12, sign of eq. 4 corrected; k_corr load axis = IMEP (bar);
    the thermocouple: the probe''s physics (film, radiation, conduction to the boss,
    a flow-dependent lag)'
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
    value: 80.87323972428918
    unit: W/K/(kg/s)^0.8
    relative_std: 0.3392209481004612
    max_abs_correlation: 0.6926544887085877
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 5.934244716159654
    unit: 1/s/(kg/s)^0.8
    relative_std: 0.6183013175360044
    max_abs_correlation: 0.5967489482143966
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 0.09999999999999998
    unit: 1/s
    relative_std: 1.7772881220441952
    max_abs_correlation: 0.8243787784428144
    bounds:
    - 1.0e-06
    - 0.1
  probe:
    sheet: *id004
    stated:
    - sheath_mm
    - immersion_mm
    - boss_length_mm
    - sheath_material
    - junction
    assumed:
    - pipe_id_m
    - emissivity
    - h_scale
    - capacity_factor
    - wall_loss_scale
    installation: from the probe sheet
    parameters:
      sheath_m:
        value: 0.0045
        unit: m
        std: 0.03
        std_kind: relative (log)
        prior: 0.0045000000000000005
        prior_std: 0.03
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      immersion_m:
        value: 0.036000000000000004
        unit: 'm (effective: with the sheath''s conductivity)'
        std: 0.16007810593582122
        std_kind: relative (log)
        prior: 0.036000000000000004
        prior_std: 0.16007810593582122
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      pipe_id_m:
        value: 0.05188664793559249
        unit: m
        std: 0.35
        std_kind: relative (log)
        prior: 0.051886647935592486
        prior_std: 0.35
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      emissivity:
        value: 0.72
        unit: '-'
        std: 0.09
        std_kind: absolute
        prior: 0.72
        prior_std: 0.09
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      h_scale:
        value: 1.15
        unit: '- (on Hilpert''s cross-flow Nusselt)'
        std: 0.25
        std_kind: relative (log)
        prior: 1.15
        prior_std: 0.25
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      capacity_factor:
        value: 0.6055399494167262
        unit: '- (tip against a solid sheath)'
        std: 0.05439671022314352
        std_kind: relative (log)
        prior: 0.45
        prior_std: 0.35
        from: identified on the thermocouple
      root_link:
        value: 0.28970646860145155
        unit: '- (root = wall - b (wall - ambient))'
        std: 0.19485323430072576
        std_kind: absolute
        prior: 0.28970646860145155
        prior_std: 0.19485323430072576
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      wall_loss_scale:
        value: 1.0
        unit: '- (the duct''s outer loss at the probe)'
        std: 0.7
        std_kind: relative (log)
        prior: 1.0
        prior_std: 0.7
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
    sheath_k_W_per_m_K: 12.0
    residual_weight: the residual's own rms and correlation time (n samples count
      as n step / (2 T))
  fit:
    residual_rms_K: 0.6296913472013387
    samples: 142
    steady_windows_step1: 1
    evaluations: 57
    status: '`ftol` termination condition is satisfied.'
    seconds: 22.49
    recordings:
    - cal-steady-closed
    - cal-steps
    - cal-wltp-overrun
  lut:
    model: 'eq. 15: T_ti = T_int + Delta T(n, BMEP), nominal steady windows'
    unit: K
    windows: 1
    values: *id005
    residual_rms_K: 1.7053025658242404e-13
recordings:
- recording: cal-steady-closed
  used: true
  engine_id: cell-A
  windows: 4
  cycles: 533
  sha256: 7b3a7c38a472739f2407d705e8d47092527f02acf3300af656c775db3c506a58
- recording: cal-steps
  used: false
  why: no steady window
  sha256: 8f64301a1c5182dcb20a09c2c3773cf01424f399f30c87cbab589682b3ffe0ae
- recording: cal-wltp-overrun
  used: false
  why: EGR not closed
  sha256: 870a80f25f54422d20fe4902b27e752abb30755a9c92b59050dca851c034e208
id: 196829a5d0b59338
