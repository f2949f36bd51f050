<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pam_study</name>
  <version>0.1.0</version>
  <description>Studies over seeds and parameters on the batch/kernel path: resumable chunks, local processes or a Dask cluster, tidy table and HTML report.</description>
  <maintainer email="maintainers@pam-ws.invalid">pam_ws maintainers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-dask</exec_depend>
  <exec_depend>python3-distributed</exec_depend>
  <exec_depend>pam_core</exec_depend>
  <exec_depend>pam_offline</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
