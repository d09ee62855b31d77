"""ROS 2 launch file of the hev-ems closed loop (for real ROS 2 installs; needs launch and launch_ros).

    ros2 launch hev_ems_ros hev_ems.launch.py cycle:=nedc vehicle:=default record:=/tmp/run.mcap

Starts the EMS (hev_ems_ros/ems_node) and the simulator (hev_sim_node/sim_node) with the parameter
files installed in share/hev_ems_ros/config/ (config/ems.yaml, config/sim.yaml in the repo); the launch
ends when the simulator has played the cycle. `record:=FILE.mcap` lets the simulator record the run
(`hev-ems check FILE` afterwards). Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and ROS_DOMAIN_ID to
keep DDS on this machine (the nodes set these defaults when unset).
"""
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    config = PathJoinSubstitution([FindPackageShare("hev_ems_ros"), "config"])
    args = [
        DeclareLaunchArgument("cycle", default_value="nedc", description="bundled cycle name or CSV file"),
        DeclareLaunchArgument("vehicle", default_value="default", description="built-in vehicle or YAML file"),
        DeclareLaunchArgument("strategy", default_value="adaptive", description="adaptive, fixed or plan"),
        DeclareLaunchArgument("mode", default_value="lockstep", description="lockstep or realtime"),
        DeclareLaunchArgument("record", default_value="", description="MCAP file to record into ('' = none)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="EMS clock from /clock"),
    ]
    ems = Node(
        package="hev_ems_ros", executable="ems_node", name="hev_ems", output="screen",
        parameters=[PathJoinSubstitution([config, "ems.yaml"]), {
            "vehicle": LaunchConfiguration("vehicle"),
            "strategy": LaunchConfiguration("strategy"),
            "use_sim_time": LaunchConfiguration("use_sim_time"),
        }],
    )
    sim = Node(
        package="hev_sim_node", executable="sim_node", name="hev_sim", output="screen",
        parameters=[PathJoinSubstitution([config, "sim.yaml"]), {
            "cycle": LaunchConfiguration("cycle"),
            "vehicle": LaunchConfiguration("vehicle"),
            "mode": LaunchConfiguration("mode"),
            "record": LaunchConfiguration("record"),
        }],
        on_exit=Shutdown(reason="the simulator finished the cycle"),
    )
    return LaunchDescription([*args, ems, sim])
