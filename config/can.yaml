# The CAN bridge: the bus, the four CANopen CiA 402 drives (cyclic synchronous position mode) and
# the simulated drives used when `simulate` is true (the default: no hardware needed).
# Loaded as ROS parameters of can_bridge and by par4_ros.drives (no ROS). SI units, radians at the arm.
# On a real robot: simulate: false, interface: socketcan, channel: can0, and the drives' real data.
/**:
  ros__parameters:
    simulate: true              # simulated CiA 402 drives on python-can's in-process virtual bus
    interface: virtual          # python-can interface: virtual here, socketcan (can0) on a robot
    channel: par4_can           # bus channel (virtual: any name; socketcan: can0)
    bitrate: 1000000            # bit/s (13 frames per SYNC at 1 kHz need about 60 % of 1 Mbit/s)
    node_ids: [1, 2, 3, 4]      # CANopen node id of the drive of joint_0..joint_3
    sync_period: 0.002          # s: SYNC and RPDO period, also the drives' interpolation period (500 Hz)
    busy_wait: 0.0              # s spent spinning before each SYNC deadline (the rest sleeps); with
                                # realtime_priority the kernel wakes SYNC on time, spinning only costs CPU
    realtime_priority: 0        # SCHED_FIFO priority of the SYNC thread, e.g. 80 on the robot PC (needs
                                # root or CAP_SYS_NICE; par4_sim and par4_sim.launch.py use 80;
                                # falls back to normal scheduling with a warning); 0 = off
    boot_timeout: 2.0           # s to wait for a drive's boot-up message after NMT reset communication
    sdo_timeout: 0.2            # s per SDO request during configuration
    heartbeat_period: 0.05      # s: heartbeat producer time written to each drive (0x1017)
    heartbeat_timeout: 0.15     # s without a heartbeat before the drive counts as lost
    tpdo_stale_periods: 10      # SYNC periods without a TPDO from a drive before a quick stop (Python on
                                # a loaded 2-core machine: 3 trips on scheduler gaps of the receive thread)
    following_error_limit: 0.05 # rad at the arm: commanded minus actual above this -> quick stop
    following_error_periods: 2  # ... in this many TPDO samples in a row (as the drives' 0x6066 time out)
    max_step_per_period: 0.07   # rad at the arm per SYNC period (35 rad/s at 500 Hz, above the 30 rad/s limit)
    start_tolerance: 0.02       # rad: a trajectory must start this close to the commanded position
    enable_timeout: 1.0         # s for the drives to reach OPERATION_ENABLED after `enable`
    feedforward: actuator       # torque feed-forward: none; actuator (the decoupled I qdd + b qd - gravity of each
                                # arm, what the simulated drives model); full (Par4Dynamics per point, for a real robot)
    quick_stop_deceleration: 500.0  # rad/s^2 at the arm, written to the drives (0x6085)
    publish_rate: 200.0         # Hz of joint_states
    drive_state_rate: 50.0      # Hz of drive_states (the trajectory node's path error is their following error)
    diagnostics_rate: 2.0       # Hz of /diagnostics
    drives:                     # per joint, joint_0..joint_3
      encoder_resolution: [1048576, 1048576, 1048576, 1048576]  # counts per motor revolution (20 bit)
      gear_ratio: [10.0, 10.0, 10.0, 10.0]   # motor revolutions per arm revolution
      direction: [1, 1, 1, 1]                # +1 or -1: sign of motor counts for positive joint angles
      zero_offset: [0, 0, 0, 0]              # counts at q = 0 (arm horizontal)
      rated_torque: [2.4, 2.4, 2.4, 2.4]     # N.m at the motor (0x6076, a 750 W servo); torque objects are per mille of it
    sim:                        # the simulated drives' motor and arm model
      # 0 (or negative) = from par4.yaml's dynamics section, so the drives match the dynamic model:
      torque_limit: [0.0, 0.0, 0.0, 0.0]  # N.m at the arm; 0 = dynamics.torque_limits (70 N.m)
      inertia: [0.0, 0.0, 0.0, 0.0]  # kg m^2 at the arm; 0 = actuator inertia (i_a + i_m + m5 L^2) plus a
                                     # quarter of the plate, payload and plate-side rod masses at L^2
      gravity_torque: -1.0       # N.m: arm gravity amplitude (m4 L_G + m5 L) g; negative = from dynamics
      bandwidth: 40.0            # Hz: position loop bandwidth of the drives' controller
      damping: 0.9               # damping ratio of the position loop
      viscous_friction: 0.2      # N.m s/rad at the arm
      initial_position: [0.6, 0.6, 0.6, 0.6]  # rad: where the simulated arms rest at start
      lockstep: true             # physics clocked by SYNC: a stall of this (Python) process pauses the
                                 # simulated robot with its trajectory; false: physics on the wall clock
