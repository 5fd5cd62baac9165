<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- One ament_python package for the whole repository: it installs the three Python packages
     (bess_msgs_py, grid_sim_node, bess_dist_ctrl), the executables under lib/bess_dist_ctrl/ and
     config/ under share/bess_dist_ctrl/config/ (setup.py, setup.cfg; README "Use in a colcon workspace"). -->
<package format="3">
  <name>bess_dist_ctrl</name>
  <version>0.1.0</version>
  <description>Dual-ascent distributed voltage optimisation of BESS on the IEEE 37-bus feeder, as ROS 2 Jazzy nodes:
    the plant (grid_sim), the zone controllers (bess_ctrl), the centralised controller (central_ctrl), a bag recorder,
    bringup, replay, the in-process studies and the report.</description>
  <maintainer email="maintainers@users.noreply.bessdistctrl.example">bess-dist-ctrl maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>python3-setuptools</buildtool_depend>

  <!-- ROS 2 (every import of the */ros/ modules) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Python libraries (rosdep keys); osqp and mcap have no rosdep key: pip install osqp mcap -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
