# cycle_recorder: which topics go into the bag and how it is written.
# Topic names are relative (the node's namespace applies); absolute names (/diagnostics) are kept.
# topic_types pairs with topics: a type lets the recorder subscribe before the publisher exists (no
# lost first messages); an empty entry means "take the type from the ROS graph once it appears".
/**:
  ros__parameters:
    topics: [joint_states, playback_time, joint_trajectory, joint_trajectory_results, reference_pose, tcp_pose,
             drive_states, cycle_events, cycle_metrics, robot_description, robot_markers, scene_markers]
    topic_types:
      - sensor_msgs/msg/JointState
      - sensor_msgs/msg/TimeReference
      - trajectory_msgs/msg/JointTrajectory
      - par4_msgs/msg/TrajectoryResult        # joint_trajectory_results: the bridge's answer to each one
      - geometry_msgs/msg/PoseStamped
      - geometry_msgs/msg/PoseStamped
      - par4_msgs/msg/DriveState
      - par4_msgs/msg/CycleEvent
      - par4_msgs/msg/CycleMetrics
      - std_msgs/msg/String                   # robot_description: the URDF (robot_visualizer)
      - visualization_msgs/msg/MarkerArray    # robot_markers: mechanism and tool trail, for Foxglove's 3D panel
      - visualization_msgs/msg/MarkerArray    # scene_markers: planned path, clearance height
    output: ""              # bag directory; "" = par4_cycles_<date-time> in the working directory
    compression: zstd       # MCAP chunk compression: zstd (rosbag2's default), lz4 or none
    chunk_size: 786432      # bytes of messages per MCAP chunk (rosbag2_storage_mcap's default)
    qos_depth: 10000        # subscription history; deep so bursts wait in DDS instead of being lost
    max_queue: 200000       # messages waiting for the writer thread before new ones are dropped
    flush_interval: 1.0     # s between forced chunk flushes (and metadata.yaml updates): with reorder_window,
                            # the most a crash (SIGKILL, not SIGINT) can lose
    reorder_window: 0.25    # s of receive time held to write messages in log-time order (strict MCAP readers)
    discovery_period: 0.5   # s between looks at the ROS graph for topics still without a subscription
    # Splitting, as `ros2 bag record --max-bag-duration / --max-bag-size` (0 = that limit off): the bag
    # directory then holds <bag>_0.mcap, <bag>_1.mcap, ... listed in metadata.yaml, each file complete
    # on its own; par4-analyze and ros2 bag read them as one recording. An MCAP file keeps about 1 kB of
    # chunk index in the recorder's memory per chunk (one per flush_interval) until the file is closed:
    # the duration limit is what bounds the recorder's memory (~3.7 MB per hour-long file of the
    # default topics), whatever the data rate. rosbag2 does not split by default; one hour here keeps
    # a recording of minutes in one file, as ros2 bag would, and a recorder left running for days flat.
    max_bag_duration: 3600  # s of log time per file (integer, as rosbag2's); 0 = no split by duration
    max_bag_size: 0         # bytes per file, 0 = no split by size, else >= 65536 (a file exceeds it by at most a chunk)
