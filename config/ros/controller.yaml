# Zone controller (bess_ctrl_<N>); bringup passes bess_node and config_file with -p.
/**:
  ros__parameters:
    use_sim_time: true
    diagnostics_period_s: 1.0   # wall seconds between OK diagnostics reports; warnings go out at once
    expected_recorders: 1       # recorders the round topics must reach before activation succeeds
    match_timeout_s: 20.0       # how long activation waits for the round's subscribers to match
    bess_node: 0                # 1-based node number of this controller's BESS (required)
    mode: distributed           # distributed (accelerated steps) | paper_exact
    neighbour_timeout_s: 1.0    # steady-clock wait before using a silent neighbour's last packet (< round_deadline_s)
    plant_timeout_s: 10.0       # steady-clock wait for a measurement before the plant is reported lost (ERROR)
    catch_up_s: 0.3             # a plant heard again: follow its newest measurement of this long (skips a backlog)
