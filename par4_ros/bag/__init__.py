"""rosbag2 bags for par4_ros, without ROS: MCAP writing as Jazzy does it, MCAP/sqlite3 reading."""
from .errors import BagError
from .msgdefs import TypeInfo, message_definition, normalize_type_name, type_info
from .reader import BagMessage, BagReader, FileSummary, MessageBatch, TopicSummary
from .writer import BagWriter, QueuedBagWriter, qos_profile

__all__ = ["BagError", "BagMessage", "BagReader", "BagWriter", "FileSummary", "MessageBatch", "QueuedBagWriter",
           "TopicSummary", "TypeInfo", "message_definition", "normalize_type_name", "qos_profile", "type_info"]
