# Bag recorder; bringup passes bag:=<dir>.
/**:
  ros__parameters:
    use_sim_time: true
    bag: ""
