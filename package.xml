<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>requbis_ros</name>
  <version>0.1.0</version>
  <description>ROS 2 nodes of the ReQuBiS reconfigurable snake robot: simulation, driver, gaits.</description>
  <maintainer email="requbis@example.com">ReQuBiS maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>requbis_msgs</exec_depend>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <!-- rosdep key from rosdistro rosdep/python.yaml; installs pybullet with pip -->
  <exec_depend>python3-pybullet-pip</exec_depend>
  <!-- ROBOTIS DynamixelSDK ROS package (ros-jazzy-dynamixel-sdk); it installs the
       Python module dynamixel_sdk. On PyPI it is the dynamixel-sdk wheel. -->
  <exec_depend>dynamixel_sdk</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
