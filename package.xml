<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypenamespace="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ibnlf_ros</name>
  <version>0.1.0</version>
  <description>
    Adaptive neural-network task-space controller with an integral barrier Lyapunov
    functional (iBLF): the end-effector never leaves its constraint box. Controller node for
    ros2_control's effort interface, a simulated RRP plant (sim_plant), MCAP recording and
    analysis of runs, and an end-to-end reproduction of the paper.
  </description>
  <maintainer email="maintainers@ibnlf-ros.invalid">ibnlf_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key resolves with rosdep install (the command is in the README; checked
       against ros/rosdistro rosdep/*.yaml, August 2026); see the README, "On a real ROS 2
       Jazzy install". -->
  <!-- hot_path: compiled (ibnlf_ros/nodes/hotpath_rt.c) is compiled at build time against
       rcl and the C message types of these packages (a failed build only warns: the python
       hot path needs none of it) -->
  <build_depend>rcl</build_depend>
  <build_depend>sensor_msgs</build_depend>
  <build_depend>std_msgs</build_depend>
  <build_depend>rosgraph_msgs</build_depend>
  <build_depend>geometry_msgs</build_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the installed launch files (share/ibnlf_ros/launch) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <!-- robots from their URDF (robot: urdf, model: urdf): Pinocchio, released into Jazzy as
       ros-jazzy-pinocchio (on PyPI: pin). The Panda URDF of the panda scenario comes from
       example-robot-data, which is NOT released into Jazzy (jazzy/distribution.yaml has no
       such repository), so rosdep has no key for it: on a ROS install,
       `pip install example-robot-data==6.0.0` (or build it from source in the workspace, where
       package://example-robot-data/... resolves share/example-robot-data). Only the panda
       scenario needs it; without it that scenario fails naming the missing package. -->
  <exec_depend>pinocchio</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- the bag writer and reader use `mcap`; rosdep has no key for it (python3-mcap-pip does
       not exist), but mcap-ros2-support (pip) pulls it in, and the tests read bags with it -->
  <exec_depend>mcap-ros2-support</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- test_iblf.py checks the iBLF against mpmath, which has no rosdep key (python3-mpmath
       does not exist); the python3-sympy package depends on it (Debian, Ubuntu, Fedora), and
       `pip install mpmath` is the fallback the README gives -->
  <test_depend>python3-sympy</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
