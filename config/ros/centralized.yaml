# Centralised controller (central_ctrl).
/**:
  ros__parameters:
    use_sim_time: true
    diagnostics_period_s: 1.0   # wall seconds between OK diagnostics reports; warnings go out at once
    expected_recorders: 1       # recorders the round topics must reach before activation succeeds
    match_timeout_s: 20.0       # how long activation waits for the round's subscribers to match
    plant_timeout_s: 10.0       # steady-clock wait for grid/state before the plant is reported lost (ERROR)
