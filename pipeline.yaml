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

outputs:
  cycle_metrics.parquet: pegging.cycles
