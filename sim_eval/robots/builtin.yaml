# The built-in robots of xembody, in the same form as a user's robots file (docs/robots.md).
# package://example-robot-data/ is the share folder of the installed example-robot-data wheel.
# pepper_arm's D–H table: paper 004 gives the joint order and the link lengths d = 0.1812 and
# 0.2195 m; the twists, offsets and speeds are our choices (docs/robots.md).
robots:
- name: panda
  display: Franka Emika Panda
  urdf: package://example-robot-data/robots/panda_description/urdf/panda.urdf
  arm_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  ee_link: panda_hand
  ee_offset: [0.0, 0.0, 0.1034]
  approach_axis: [0.0, 0.0, 1.0]
  gripper:
    type: parallel
    max_opening_m: 0.08
    joints: [panda_finger_joint1, panda_finger_joint2]
    closed: [0.0, 0.0]
    opened: [0.04, 0.04]
  control_rate_hz: 15.0
  action_convention: joint_position
  camera:
    width: 128
    height: 96
    fov_y_deg: 55.0
    rate_hz: 10.0
    eye: [1.05, 0.45, 0.65]
    target: [0.45, 0.0, 0.05]
  home_q: [0.0, -0.5, 0.0, -2.3, 0.0, 1.9, 0.785]
  rgba: [0.92, 0.92, 0.92, 1.0]
- name: ur5
  display: Universal Robots UR5
  urdf: package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf
  arm_joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
  ee_link: tool0
  ee_offset: [0.0, 0.0, 0.15]
  approach_axis: [0.0, 0.0, 1.0]
  gripper:
    type: parallel
    max_opening_m: 0.085
  control_rate_hz: 10.0
  action_convention: ee_delta
  camera:
    width: 128
    height: 96
    fov_y_deg: 60.0
    rate_hz: 10.0
    eye: [0.5, -0.85, 0.7]
    target: [0.45, 0.0, 0.05]
  home_q: [0.0, -1.9, 1.9, -1.57, -1.57, 0.0]
  rgba: [0.45, 0.6, 0.8, 1.0]
  ee_delta_scale: [0.03, 0.12]
- name: xarm7
  display: UFACTORY xArm7
  urdf: package://example-robot-data/robots/xarm_description/urdf/xarm7.urdf
  arm_joints: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
  ee_link: link7
  ee_offset: [0.0, 0.0, 0.17]
  approach_axis: [0.0, 0.0, 1.0]
  gripper:
    type: parallel
    max_opening_m: 0.085
  control_rate_hz: 20.0
  action_convention: joint_position
  camera:
    width: 128
    height: 96
    fov_y_deg: 50.0
    rate_hz: 15.0
    eye: [1.05, -0.45, 0.6]
    target: [0.42, 0.0, 0.05]
  home_q: [0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0]
  rgba: [0.8, 0.8, 0.85, 1.0]
- name: kinova
  display: Kinova Jaco2 6-DoF (j2s6s200)
  urdf: package://example-robot-data/robots/kinova_description/robots/kinova.urdf
  arm_joints: [j2s6s200_joint_1, j2s6s200_joint_2, j2s6s200_joint_3, j2s6s200_joint_4, j2s6s200_joint_5, j2s6s200_joint_6]
  ee_link: j2s6s200_end_effector
  ee_offset: [0.0, 0.0, 0.0]
  approach_axis: [1.0, 0.0, 0.0]
  gripper:
    type: parallel
    max_opening_m: 0.1
  control_rate_hz: 10.0
  action_convention: ee_delta
  camera:
    width: 128
    height: 96
    fov_y_deg: 60.0
    rate_hz: 5.0
    eye: [0.85, 0.65, 0.7]
    target: [0.42, 0.0, 0.05]
  home_q: [4.7, 2.9, 1.0, 4.2, 1.45, 1.3]
  rgba: [0.25, 0.25, 0.3, 1.0]
  ee_delta_scale: [0.02, 0.1]
- name: so101
  display: SO-101 (LeRobot)
  urdf: package://example-robot-data/robots/so_arm_description/urdf/so101.urdf
  arm_joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll]
  ee_link: gripper_frame_link
  ee_offset: [0.0, 0.0, 0.0]
  approach_axis: [0.0, 0.0, 1.0]
  gripper:
    type: jaw
    max_opening_m: 0.06
    joints: [gripper]
    closed: [0.0]
    opened: [1.2]
  control_rate_hz: 30.0
  action_convention: joint_position
  camera:
    width: 96
    height: 96
    fov_y_deg: 60.0
    rate_hz: 15.0
    eye: [0.42, 0.3, 0.32]
    target: [0.2, 0.0, 0.02]
  home_q: [0.0, 0.0, 0.0, 0.0, 0.0]
  rgba: [0.95, 0.75, 0.2, 1.0]
  approach_tolerance_deg: 60.0
- name: z1
  display: Unitree Z1
  urdf: package://example-robot-data/robots/z1_description/urdf/z1.urdf
  arm_joints: [joint1, joint2, joint3, joint4, joint5, joint6]
  ee_link: gripperStator
  ee_offset: [0.08, 0.0, 0.0]
  approach_axis: [1.0, 0.0, 0.0]
  gripper:
    type: jaw
    max_opening_m: 0.07
    joints: [jointGripper]
    closed: [0.0]
    opened: [-1.2]
  control_rate_hz: 25.0
  action_convention: ee_delta
  camera:
    width: 128
    height: 96
    fov_y_deg: 55.0
    rate_hz: 12.5
    eye: [0.75, -0.55, 0.55]
    target: [0.36, 0.0, 0.05]
  home_q: [0.0, 1.0, -1.0, 0.0, 0.0, 0.0]
  rgba: [0.2, 0.2, 0.2, 1.0]
  ee_delta_scale: [0.015, 0.08]
- name: pepper_arm
  display: Pepper right arm (5-DoF, from D–H table)
  dh:
    base:
      rpy: [-pi/2, 0.0, 0.0]
      xyz: [0.0, 0.0, 0.35]
    torso_offset: [0.0, 0.15]
    rows:
    - name: RShoulderPitch
      d: 0.0
      a: 0.0
      alpha: pi/2
      offset: 0.0
      lower: -2.0857
      upper: 2.0857
      velocity: 2.0
    - name: RShoulderRoll
      d: 0.0
      a: 0.0
      alpha: pi/2
      offset: pi/2
      lower: -1.562
      upper: 0.0087
      velocity: 2.0
    - name: RElbowYaw
      d: 0.1812
      a: 0.0
      alpha: -pi/2
      offset: 0.0
      lower: -2.0857
      upper: 2.0857
      velocity: 2.0
    - name: RElbowRoll
      d: 0.0
      a: 0.0
      alpha: pi/2
      offset: 0.0
      lower: 0.0087
      upper: 1.562
      velocity: 2.0
    - name: RWristYaw
      d: 0.2195
      a: 0.0
      alpha: 0.0
      offset: 0.0
      lower: -1.8239
      upper: 1.8239
      velocity: 2.0
  arm_joints: [RShoulderPitch, RShoulderRoll, RElbowYaw, RElbowRoll, RWristYaw]
  ee_link: tool
  ee_offset: [0.0, 0.0, 0.0]
  approach_axis: [0.0, 0.0, 1.0]
  gripper:
    type: hand
    max_opening_m: 0.07
  control_rate_hz: 12.0
  action_convention: joint_position
  camera:
    width: 96
    height: 96
    fov_y_deg: 60.0
    rate_hz: 6.0
    eye: [0.6, -0.45, 0.5]
    target: [0.22, -0.05, 0.05]
  home_q: [0.5, -0.3, 0.0, 0.5, 0.0]
  rgba: [0.95, 0.95, 0.97, 1.0]
  approach_tolerance_deg: 180.0
  notes: 'D–H table: paper 004 Table 1 link lengths; other entries chosen (docs/robots.md)'
