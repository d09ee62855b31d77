<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hev_ems_ros</name>
  <version>0.1.0</version>
  <description>Online energy management (adaptive PMP) of a parallel hybrid electric vehicle: the EMS node
    (ems_node), the hev-ems library and the launch file of the closed loop.</description>
  <maintainer email="hev-ems@example.invalid">hev-ems</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>hev_ems_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>hev_sim_node</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
