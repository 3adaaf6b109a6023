# Topic mapping for a ROS 2 bag of a Panda (see assets/readers/ros2_mapping.py for every key).
robot: panda
control_rate_hz: 15
instruction: "pick up the red cube and place it on the blue plate"
action_convention: joint_position
topics:
  /joint_states:
    feature: observation.state
    fields: [position]
    joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  /arm_controller/command:
    feature: action
    fields: [position]
  /camera/color/image_raw/compressed:
    feature: observation.images.rgb
  /tf:
    feature: ee_pose
    child_frame: panda_hand
