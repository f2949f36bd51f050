cmake_minimum_required(VERSION 3.21)   # get_directory_property(IMPORTED_TARGETS) below
project(pam_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

# rclpy uses the C type supports only: the C++ generators are left out (no C++ code generated nor
# compiled: the clean build takes about two thirds of the time, the install 2.8 MB instead of 4.5)
list(FILTER AMENT_EXTENSIONS_rosidl_generate_idl_interfaces EXCLUDE REGEX "^rosidl_(generator|typesupport)(_[a-z]+)?_cpp:")
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TrialStatus.msg"
  "msg/ControllerLoop.msg"
  "msg/PlantLoop.msg"
  "msg/Verdict.msg"
  "msg/TrialSummary.msg"
  "action/RunTrials.action"
)

# The ROS wheels from PyPI export their *__rosidl_generator_py targets with the include directory of
# the machine they were built on (/opt/python/.../include/python3.11), which does not exist here
# ("Imported target ... includes non-existent path"): point those at this Python's and numpy's
# include directories (docs/platform notes, "Custom interfaces").
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
get_directory_property(_pam_imported IMPORTED_TARGETS)
foreach(_target IN LISTS _pam_imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_includes ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(_includes MATCHES "^/opt/python/")
      set_target_properties(${_target} PROPERTIES
        INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
