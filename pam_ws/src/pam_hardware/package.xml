<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_hardware</name>
  <version>0.1.0</version>
  <description>The plant side, ROS-free: the device backend interface, the plant-side duties (PlantSide), the simulator, serial line and fault-injecting backends, the fake device on a pty.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_offline</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
