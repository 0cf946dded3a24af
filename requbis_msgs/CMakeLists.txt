cmake_minimum_required(VERSION 3.8)
project(requbis_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

# List every interface file here; adding a line re-runs CMake on the next
# `colcon build` so the new interface is generated.
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ModeState.msg"
  "msg/Stability.msg"
  "srv/SetAttachment.srv"
  "srv/SetGait.srv"
  "srv/SetMode.srv"
  DEPENDENCIES builtin_interfaces geometry_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
