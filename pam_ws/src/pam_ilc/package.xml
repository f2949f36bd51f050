<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_ilc</name>
  <version>0.1.0</version>
  <description>Error-tracking barrier neuro-adaptive ILC (29)-(46), the PD-ILC (76) and PID (77) baselines, the weight store and the 1 kHz ILC node.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>pam_contract</exec_depend>
  <exec_depend>pam_interfaces</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_offline</exec_depend>
  <exec_depend>pam_ros</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
