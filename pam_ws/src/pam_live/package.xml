<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_live</name>
  <version>0.1.0</version>
  <description>pam_live: the contract topics of a running stack on the Foxglove WebSocket protocol (foxglove-sdk), decimated, in a process of its own; a Foxglove layout.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <!-- the Foxglove WebSocket server: PyPI foxglove-sdk (requirements.txt), no rosdep key of its own -->
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_contract</exec_depend>
  <exec_depend>pam_ilc</exec_depend>
  <exec_depend>pam_ros</exec_depend>
  <exec_depend>pam_tools</exec_depend>
  <exec_depend>pam_interfaces</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
