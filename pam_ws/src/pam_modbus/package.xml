<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_modbus</name>
  <version>0.1.0</version>
  <description>A Modbus TCP device backend (pymodbus) as a plugin, its register map, and the simulated joint served behind that map.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-pymodbus</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_hardware</exec_depend>
  <exec_depend>pam_bringup</exec_depend>
  <exec_depend>pam_offline</exec_depend>
  <exec_depend>pam_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
