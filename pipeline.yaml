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

  resonance:                     # per block: the tracked chamber mode per slice, quality, excitation
    function: resonance
    inputs:
      batch: recording.pressure
      engine: recording.engine
    params:
      window_deg: [90.0, 140.0]          # after combustion, before EVO, away from the bowl near TDC
      reference_window_deg: [-130.0, -40.0]  # compression: the non-acoustic background of the same cycle
      band_Hz: [3000.0, 14000.0]         # below the instrument noise band
      slice_samples: 128
      hop_samples: 32
      highpass_order: 4
      peak_exclusion_Hz: 600.0

  trapped_mass:                  # eq. 1 per slice after pegging, median per cycle
    function: trapped_mass
    inputs:
      resonance: resonance.resonance
      cycles: pegging.cycles
      can: recording.can
      info: recording.info
      engine: recording.engine
    params:
      k_b_factor: 1.0                    # uncalibrated until resotherm calibrate exists
      lambda_default: 1.6
      min_excitation_ratio: 4.0
      min_slice_share: 0.5

outputs:
  cycle_metrics.parquet: pegging.cycles
  resonance_mass.parquet: trapped_mass.mass
