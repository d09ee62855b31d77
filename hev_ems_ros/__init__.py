"""hev-ems: energy management of parallel hybrid electric vehicles (ROS-free core + ROS 2 nodes)."""
__version__ = "0.1.0"
