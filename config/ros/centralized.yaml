# Centralised controller (central_ctrl).
/**:
  ros__parameters:
    use_sim_time: true
