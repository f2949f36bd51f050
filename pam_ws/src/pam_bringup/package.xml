<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_bringup</name>
  <version>0.1.0</version>
  <description>Bring-up without launch: start/stop of the three PAM nodes, the pam_experiment command (realtime and lockstep), and the loop benchmark.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>pam_contract</exec_depend>
  <exec_depend>pam_live</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_hardware</exec_depend>
  <exec_depend>pam_ilc</exec_depend>
  <exec_depend>pam_offline</exec_depend>
  <exec_depend>pam_plant</exec_depend>
  <exec_depend>pam_reference</exec_depend>
  <exec_depend>pam_ros</exec_depend>
  <exec_depend>pam_interfaces</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
