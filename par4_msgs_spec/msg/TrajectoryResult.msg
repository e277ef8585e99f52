# The CAN bridge's answer to each joint_trajectory it received, published on joint_trajectory_results
# (reliable; one refused for its sender is answered NOT_A_SOURCE from its header alone, unread: source
# is then its node where the graph names it, else the publisher as refused, e.g. "unnamed publisher
# <gid>", or "/ns/trajectory (<gid>)" for an impostor of a source's name): a topic has no reply of its
# own, and a sender needs to know when nothing of what it sent is played (ros2_control's topic interface says it only in the controller's log).

std_msgs/Header header    # stamp: the trajectory's own header.stamp (its sender matches the answer to it);
                          # frame_id: as it came
string source             # the sender, as the bridge's command source check identified it (fully qualified)
uint32 points             # points in the trajectory
ErrorCode error_code      # SUCCESS (message: "late: ..." where it started after its stamp), or why none of
                          # it is played: DRIVE_FAULT, TIMED_OUT, JOINT_LIMITS, NOT_HOMED, FOREIGN_STREAM ...
