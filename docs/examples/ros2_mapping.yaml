# Topic mapping for a ROS 2 bag of a Panda (see assets/readers/ros2_mapping.py for every key).
# `robot` is required: a registry name (`xembody robots`), or the robot's own name (ingested and
# flagged unregistered_robot).
robot: panda
control_rate_hz: 15
instruction: "pick up the red cube and place it on the blue plate"
action_convention: joint_position
topics:
  /joint_states:
    feature: observation.state
    fields: [position]
    joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  /arm_controller/command:           # a bag without a command topic: drop this entry and set
    feature: action                  #   `action_from: next_state` (action[t] = state[t+1]; the
    fields: [position]               #   last tick, which has no next state, is dropped)
  /camera/color/image_raw/compressed:
    feature: observation.images.rgb
  /tf:
    feature: ee_pose
    child_frame: panda_hand
