cmake_minimum_required(VERSION 3.8)
project(par4_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ErrorCode.msg"
  "msg/MotionLimits.msg"
  "msg/CycleSpec.msg"
  "msg/DriveState.msg"
  "msg/CycleMetrics.msg"
  "msg/CycleEvent.msg"
  "msg/PartDetection.msg"
  "msg/PickEvent.msg"
  "msg/GripperCommand.msg"
  "msg/GripperState.msg"
  "msg/TrajectoryResult.msg"
  "srv/SolveIK.srv"
  "srv/SolveFK.srv"
  "srv/SolveIKBatch.srv"
  "srv/SolveFKBatch.srv"
  "srv/AnalyzePose.srv"
  "srv/PlanCycle.srv"
  "action/RunCycles.action"
  "action/MoveTo.action"
  "action/PickPlace.action"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
