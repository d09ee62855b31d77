<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hev_sim_node</name>
  <version>0.1.0</version>
  <description>Drive-cycle simulator node (sim_node) of the hev-ems closed loop: plays a cycle on the
    quasi-static plant, publishes demand, state and /clock, applies the EMS's torque split.</description>
  <maintainer email="hev-ems@example.invalid">hev-ems</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>hev_ems_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
