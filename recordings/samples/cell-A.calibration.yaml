# resotherm calibration 77295a602f88c6f5
calibration_version: 2
created_at: '2026-12-25T16:26:43+00:00'
tool_version: 0.1.0
engine_ids:
- cell-A
stage_params:
  trapped_mass:
    k_b_factor: 1.274952
    k_b_factor_u: 0.002725
    k_b_point_u: 0.001426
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
    - - 1.0268
      - 139.2966
      - 38.814
      - 18.7952
      - 3.4686
      - 1.0
    - - 3.7436
      - 111.3164
      - 67.5321
      - 136.8541
      - 12.7744
      - 12.2693
    - - 145.9259
      - 2.5866
      - 172.6876
      - 18.0162
      - 388.2993
      - 195.7408
    - - 5.5256
      - 2.4075
      - 101.657
      - 147.7954
      - 86.0413
      - 555.058
    - - 1.2365
      - 3.6037
      - 18.2813
      - 37.4654
      - 300.0278
      - 1827.2054
    - - 1.0
      - 2.2931
      - 5.0993
      - 27.4416
      - 385.8252
      - 4962.1801
    k_w2_W_per_K: 119.19932
    k_wg: 2.7964435
    k_amb_per_s: 0.0696283
    map_speed_range_rpm: &id002
    - 999.9
    - 2800.0
    map_load_range_bar: &id003
    - -0.402
    - 16.433
    model_u_K: 0.728
    probe_model: physical
    calibrated: true
    calibration_coolant_K: 361.61
    probe:
      sheath_m: 0.0045
      immersion_m: 0.036
      pipe_id_m: 0.0518866
      emissivity: 0.72
      h_scale: 1.15
      capacity_factor: 0.569433
      root_link: 0.289706
      wall_loss_scale: 1.0
      wall_mass_scale: 1.0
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
      - 0.0
    - - 0.0
      - 0.025625
      - 0.0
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
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0081
      - 0.0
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
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.00154388
      - 0.0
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
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.49
      - 0.0
    - - 0.0
      - 0.0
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
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
    - - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
      - 172.69
resonance:
  k_b_factor:
    value: 1.2749517259221508
    unit: '-'
    meaning: k_b = factor * 1.8412 (the (1,0) root)
  k_b_effective:
    value: 2.3474204397601457
    unit: '-'
  k_b_factor_u:
    value: 0.0027250127009151195
    unit: '-'
    meaning: 'relative standard uncertainty of k_b_factor: the windows'' standard
      error and the reference''s class, combined in quadrature'
    scatter: 0.000713127708449104
    reference: 0.0026300462147252936
    mass_exponent: 2.107570477973947
  k_b_point_u:
    value: 0.001426255416898208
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
    cycles: 260
    windows: 4
    residual_mad: 0.006877175868472831
    window_ratio_std: 0.003014627448914614
    factor_window_std: 0.0018184068053801869
    residual_share_median: 0.0327306760741103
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
    level:
      unit: W/K/(kg/s)^0.8
      at_steady_windows: 103.425
      step1_eq14: null
      coolant_K: 361.61
      prior: null
      note: 'the paper''s step 1, then the joint fit; the head''s ports (43.5) not
        used: fewer than 3 steady windows gave step 1 a value'
  k_w2:
    value: 119.19931835286708
    unit: W/K/(kg/s)^0.8
    relative_std: 0.1507635358886521
    max_abs_correlation: 0.6142695106385446
    bounds:
    - 1.0
    - 5000.0
  k_wg:
    value: 2.7964435435975497
    unit: 1/s/(kg/s)^0.8
    relative_std: 0.2918863219093545
    max_abs_correlation: 0.5931441043058611
    bounds:
    - 0.0001
    - 10.0
  k_amb_per_s:
    value: 0.06962833369028261
    unit: 1/s
    relative_std: 0.9287895817020843
    max_abs_correlation: 0.9423666729226552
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
    - wall_mass_scale
    warnings: []
    installation: from the probe sheet
    parameters:
      sheath_m:
        value: 0.0045
        unit: m
        std: 0.03
        std_kind: relative (log)
        prior: 0.0045000000000000005
        prior_std: 0.03
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      immersion_m:
        value: 0.036000000000000004
        unit: 'm (effective: with the sheath''s conductivity)'
        std: 0.16007810593582122
        std_kind: relative (log)
        prior: 0.036000000000000004
        prior_std: 0.16007810593582122
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      pipe_id_m:
        value: 0.05188664793559249
        unit: m
        std: 0.35
        std_kind: relative (log)
        prior: 0.051886647935592486
        prior_std: 0.35
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      emissivity:
        value: 0.72
        unit: '-'
        std: 0.09
        std_kind: absolute
        prior: 0.72
        prior_std: 0.09
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      h_scale:
        value: 1.15
        unit: '- (on Hilpert''s cross-flow Nusselt)'
        std: 0.25
        std_kind: relative (log)
        prior: 1.15
        prior_std: 0.25
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      capacity_factor:
        value: 0.5694330359318501
        unit: '- (tip against a solid sheath)'
        std: 0.03929225770313679
        std_kind: relative (log)
        prior: 0.45
        prior_std: 0.35
        from_prior_sd: 0.6725531692691155
        from: identified on the thermocouple
      root_link:
        value: 0.28970646860145155
        unit: '- (root = wall - b (wall - ambient))'
        std: 0.19485323430072576
        std_kind: absolute
        prior: 0.28970646860145155
        prior_std: 0.19485323430072576
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      wall_loss_scale:
        value: 1.0
        unit: '- (the duct''s outer loss at the probe)'
        std: 0.7
        std_kind: relative (log)
        prior: 1.0
        prior_std: 0.7
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
      wall_mass_scale:
        value: 1.0
        unit: '- (the duct wall''s heat capacity at the probe against a 6 mm steel
          pipe''s)'
        std: 0.7
        std_kind: relative (log)
        prior: 1.0
        prior_std: 0.7
        from_prior_sd: 0.0
        from: 'held at its prior: the thermocouple cannot tell it from the manifold''s
          heat loss'
    sheath_k_W_per_m_K: 12.0
    residual_weight: the residual's own rms and correlation time (n samples count
      as n step / (2 T))
  fit:
    residual_rms_K: 0.7278137161716898
    samples: 142
    steady_windows_step1: 1
    evaluations: 40
    status: '`xtol` termination condition is satisfied.'
    seconds: 25.19
    recordings:
    - cal-steady-closed
    - cal-steps
    - cal-wltp-overrun
  lut:
    model: 'eq. 15: T_ti = T_int + Delta T(n, BMEP), nominal steady windows'
    unit: K
    windows: 1
    values: *id005
    residual_rms_K: 2.842170943040401e-14
recordings:
- recording: cal-steady-closed
  used: true
  engine_id: cell-A
  windows: 4
  cycles: 534
  sha256: 5985351c9d6f8a9f3d74536f9db4084e78776d770cd2b7daeb32cd8354856d10
- recording: cal-steps
  used: false
  why: no steady window
  sha256: d91db56f91c250d12e345fec8432be7ad661b9edc06b083468adab80138e6425
- recording: cal-wltp-overrun
  used: false
  why: EGR not closed
  sha256: 939fe86200896b5c8fd7ad4297f9b92eb43069aa6dcbdc05409f3946f8e7aa75
id: 77295a602f88c6f5
