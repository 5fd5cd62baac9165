<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS defaults bringup hands every node of a feeder (FASTRTPS_DEFAULT_PROFILES_FILE, unless already set).

     A reliable reader delivers in order, so after a link outage the messages sent during it must be
     repaired (or given up) before any newer one is delivered; the writer offers that repair with its
     heartbeat, every 3 s by default. Measured in the fault campaign's partition_heal (plant and
     controllers in two network namespaces, the link down 6 s): with 3 s the controllers were optimised
     again 1 to 3 periods of 1 s after the link came back, with 100 ms always 1 (the period the link
     came back in). The round topics' QoS stays the ROS one (grid_sim_node.ros.common); only the RTPS
     timing changes. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <publisher profile_name="bess_feeder_writer" is_default_profile="true">
    <times>
      <initialHeartbeatDelay><sec>0</sec><nanosec>10000000</nanosec></initialHeartbeatDelay>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      <nackResponseDelay><sec>0</sec><nanosec>5000000</nanosec></nackResponseDelay>
    </times>
  </publisher>
</profiles>
