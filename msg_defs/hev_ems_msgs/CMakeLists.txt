cmake_minimum_required(VERSION 3.16)
project(hev_ems_msgs C CXX)

if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
endif()

# A standard ROS 2 interface package: `colcon build` on a ROS 2 install, or plain CMake against a
# prefix holding the ROS 2 wheels from PyPI (see tools/build_msgs.sh and cmake/fix_python_include.cmake).
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/PowertrainDemand.msg"
  "msg/TorqueSplit.msg"
  "msg/PowertrainState.msg"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
