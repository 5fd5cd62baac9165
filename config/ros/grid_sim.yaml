# Plant node (grid_sim). bringup overrides case/mode/plant_model/periods from its command line.
/**:
  ros__parameters:
    use_sim_time: true          # the plant publishes /clock; its own clock follows it
    diagnostics_period_s: 1.0   # wall seconds between OK diagnostics reports; warnings go out at once
    case: static                # static | day
    mode: distributed           # none | centralized | distributed (which controllers answer)
    plant_model: lindistflow    # lindistflow | distflow
    periods: 0                  # 0 = the whole case
    expected_recorders: 1       # subscribers (besides controllers) to wait for before period 0
    round_deadline_s: 2.0       # steady-clock wait for a round's setpoints; then the missing BESS go to fallback
    resend_after_s: 0.25        # steady-clock wait before a late round's opening messages go out again (< deadline)
