rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  duration:
    nanoseconds: 9000000000
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  message_count: 1534
  topics_with_message_count:
    - topic_metadata:
        name: /cam/left/compressed
        type: sensor_msgs/msg/CompressedImage
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 271
    - topic_metadata:
        name: /joint_states
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 450
    - topic_metadata:
        name: /teleop/head
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 271
    - topic_metadata:
        name: /teleop/left_wrist
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 271
    - topic_metadata:
        name: /teleop/right_wrist
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles: ""
      message_count: 271
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - r0000_cup_passing_0.mcap
