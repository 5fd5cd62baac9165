# Bag recorder; bringup passes bag:=<dir>.
/**:
  ros__parameters:
    use_sim_time: true
    bag: ""
    flush_interval_s: 2.0       # wall s between pushes of the open MCAP chunk to disk (bounds what a SIGKILL loses)
