<?xml version="1.0" encoding="UTF-8"?>
<!--
  par4_ros SROS2 access control policy: one enclave per node process, one for an operator (who may
  move the robot) and one for a read-only client (who may watch, plan, solve and stop).
  Names are relative to each profile's ns (the stack's namespace, "/" here: for a namespaced stack,
  set every ns="/robot1"); "~name" is the node's private name. What each may use:

    kinematics   serves solve_ik, solve_fk, solve_ik_batch, solve_fk_batch, analyze_pose (its
                 companion node kinematics_services); joint_states -> tcp_pose
    trajectory   serves plan_cycle and the actions run_cycles, move_to, pick_place; joint_states,
                 drive_states, joint_trajectory_results, part_detections, conveyor/<belt>/speed -> joint_trajectory,
                 reference_pose, cycle_events, cycle_metrics, pick_events, gripper_command
    can_bridge   serves enable, disable, halt, reset_fault, home, calibrate; joint_trajectory, gripper_command
                 -> joint_trajectory_results, joint_states, drive_states, playback_time, /diagnostics
    recorder     subscribes what config/recorder.yaml records
    visualizer   joint_states, joint_trajectory -> robot_description, robot_joint_states, robot_markers,
                 scene_markers (for RViz / Foxglove; rviz2 and robot_state_publisher are not ours)
    operator     calls everything, including enable, reset_fault and the actions; may publish nothing
                 on joint_trajectory or gripper_command: only the trajectory enclave moves the robot
    observer     read-only: subscribes every topic, plans and solves (no motion), reads parameters;
                 may stop (halt, disable, cancel a goal) as anyone may, but not enable or move

  Checked by test/test_sros2_policy.py: valid against config/sros2/policy.xsd (the SROS2 policy
  format), and every topic, service and action the running nodes use is granted to their enclave.
  README "Security (SROS2)" goes from this file to a keystore and ROS_SECURITY_STRATEGY=Enforce.
-->
<policy version="0.2.0" xmlns:xi="http://www.w3.org/2001/XInclude">
  <contexts>
    <context path="/par4_ros/kinematics">
      <profiles>
        <profile ns="/" node="kinematics">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>tcp_pose</topic>
          </topics>
        </profile>
        <profile ns="/" node="kinematics_services">
          <topics publish="ALLOW">
            <topic>/rosout</topic>
          </topics>
          <services reply="ALLOW">
            <service>solve_ik</service>
            <service>solve_fk</service>
            <service>solve_ik_batch</service>
            <service>solve_fk_batch</service>
            <service>analyze_pose</service>
            <service>~get_type_description</service>
          </services>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/trajectory">
      <profiles>
        <profile ns="/" node="trajectory">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>drive_states</topic>
            <topic>joint_trajectory_results</topic>
            <!-- the pick_place job (config/conveyor.yaml): one speed topic per belt listed there -->
            <topic>part_detections</topic>
            <topic>conveyor/infeed/speed</topic>
            <topic>conveyor/outfeed/speed</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>joint_trajectory</topic>
            <topic>reference_pose</topic>
            <topic>cycle_events</topic>
            <topic>cycle_metrics</topic>
            <topic>pick_events</topic>
            <topic>gripper_command</topic>
          </topics>
          <services reply="ALLOW">
            <service>plan_cycle</service>
          </services>
          <actions execute="ALLOW">
            <action>run_cycles</action>
            <action>move_to</action>
            <action>pick_place</action>
          </actions>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/can_bridge">
      <profiles>
        <profile ns="/" node="can_bridge">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_trajectory</topic>
            <topic>gripper_command</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>joint_trajectory_results</topic>
            <topic>joint_states</topic>
            <topic>drive_states</topic>
            <topic>playback_time</topic>
            <topic>/diagnostics</topic>
          </topics>
          <services reply="ALLOW">
            <service>enable</service>
            <service>disable</service>
            <service>halt</service>
            <service>reset_fault</service>
            <service>home</service>
            <service>calibrate</service>
          </services>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/recorder">
      <profiles>
        <profile ns="/" node="cycle_recorder">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>playback_time</topic>
            <topic>joint_trajectory</topic>
            <topic>joint_trajectory_results</topic>
            <topic>reference_pose</topic>
            <topic>tcp_pose</topic>
            <topic>drive_states</topic>
            <topic>cycle_events</topic>
            <topic>cycle_metrics</topic>
            <topic>/diagnostics</topic>
            <topic>robot_description</topic>
            <topic>robot_markers</topic>
            <topic>scene_markers</topic>
          </topics>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/visualizer">
      <profiles>
        <profile ns="/" node="robot_visualizer">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>joint_trajectory</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>robot_description</topic>
            <topic>robot_joint_states</topic>
            <topic>robot_markers</topic>
            <topic>scene_markers</topic>
          </topics>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/operator">
      <profiles>
        <profile ns="/" node="operator">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>drive_states</topic>
            <topic>playback_time</topic>
            <topic>tcp_pose</topic>
            <topic>reference_pose</topic>
            <topic>cycle_events</topic>
            <topic>cycle_metrics</topic>
            <topic>joint_trajectory</topic>
            <topic>joint_trajectory_results</topic>
            <topic>/diagnostics</topic>
            <topic>pick_events</topic>
            <topic>gripper_state</topic>
          </topics>
          <topics publish="DENY">
            <topic>joint_trajectory</topic>
          </topics>
          <services request="ALLOW">
            <service>enable</service>
            <service>disable</service>
            <service>halt</service>
            <service>reset_fault</service>
            <service>home</service>
            <service>calibrate</service>
            <service>plan_cycle</service>
            <service>solve_ik</service>
            <service>solve_fk</service>
            <service>solve_ik_batch</service>
            <service>solve_fk_batch</service>
            <service>analyze_pose</service>
            <service>kinematics/describe_parameters</service>
            <service>kinematics/get_parameter_types</service>
            <service>kinematics/get_parameters</service>
            <service>kinematics/list_parameters</service>
            <service>kinematics/set_parameters</service>
            <service>trajectory/describe_parameters</service>
            <service>trajectory/get_parameter_types</service>
            <service>trajectory/get_parameters</service>
            <service>trajectory/list_parameters</service>
            <service>trajectory/set_parameters</service>
            <service>can_bridge/describe_parameters</service>
            <service>can_bridge/get_parameter_types</service>
            <service>can_bridge/get_parameters</service>
            <service>can_bridge/list_parameters</service>
            <service>can_bridge/set_parameters</service>
            <service>cycle_recorder/describe_parameters</service>
            <service>cycle_recorder/get_parameter_types</service>
            <service>cycle_recorder/get_parameters</service>
            <service>cycle_recorder/list_parameters</service>
            <service>robot_visualizer/describe_parameters</service>
            <service>robot_visualizer/get_parameter_types</service>
            <service>robot_visualizer/get_parameters</service>
            <service>robot_visualizer/list_parameters</service>
            <service>robot_visualizer/set_parameters</service>
          </services>
          <actions call="ALLOW">
            <action>run_cycles</action>
            <action>move_to</action>
            <action>pick_place</action>
          </actions>
        </profile>
      </profiles>
    </context>

    <context path="/par4_ros/observer">
      <profiles>
        <profile ns="/" node="observer">
          <xi:include href="common/node.xml" xpointer="xpointer(/profile/*)"/>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>drive_states</topic>
            <topic>playback_time</topic>
            <topic>tcp_pose</topic>
            <topic>reference_pose</topic>
            <topic>cycle_events</topic>
            <topic>cycle_metrics</topic>
            <topic>joint_trajectory</topic>
            <topic>joint_trajectory_results</topic>
            <topic>/diagnostics</topic>
            <topic>pick_events</topic>
            <topic>gripper_state</topic>
            <topic>run_cycles/_action/status</topic>
            <topic>move_to/_action/status</topic>
            <topic>pick_place/_action/status</topic>
          </topics>
          <services request="ALLOW">
            <!-- no motion: planning, kinematics, reading parameters -->
            <service>plan_cycle</service>
            <service>solve_ik</service>
            <service>solve_fk</service>
            <service>solve_ik_batch</service>
            <service>solve_fk_batch</service>
            <service>analyze_pose</service>
            <service>kinematics/get_parameters</service>
            <service>kinematics/list_parameters</service>
            <service>kinematics/describe_parameters</service>
            <service>trajectory/get_parameters</service>
            <service>trajectory/list_parameters</service>
            <service>trajectory/describe_parameters</service>
            <service>can_bridge/get_parameters</service>
            <service>can_bridge/list_parameters</service>
            <service>can_bridge/describe_parameters</service>
            <service>cycle_recorder/get_parameters</service>
            <service>cycle_recorder/list_parameters</service>
            <service>cycle_recorder/describe_parameters</service>
            <service>robot_visualizer/get_parameters</service>
            <service>robot_visualizer/list_parameters</service>
            <service>robot_visualizer/describe_parameters</service>
            <!-- anyone may stop the robot -->
            <service>halt</service>
            <service>disable</service>
            <service>run_cycles/_action/cancel_goal</service>
            <service>move_to/_action/cancel_goal</service>
            <service>pick_place/_action/cancel_goal</service>
          </services>
          <services request="DENY">
            <service>enable</service>
            <service>reset_fault</service>
            <service>home</service>
            <service>calibrate</service>
            <service>run_cycles/_action/send_goal</service>
            <service>move_to/_action/send_goal</service>
            <service>pick_place/_action/send_goal</service>
          </services>
          <topics publish="DENY">
            <topic>joint_trajectory</topic>
          </topics>
        </profile>
      </profiles>
    </context>
  </contexts>
</policy>
