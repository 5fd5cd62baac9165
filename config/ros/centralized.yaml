# Centralised controller (central_ctrl).
/**:
  ros__parameters:
    use_sim_time: true
    diagnostics_period_s: 1.0   # wall seconds between OK diagnostics reports; warnings go out at once
