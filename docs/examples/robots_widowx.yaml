# A robots file: the Trossen WidowX 250 6-DoF of BridgeData V2, from Interbotix's URDF.
#   xembody --robots docs/examples/robots_widowx.yaml ...   (or XEMBODY_ROBOTS=docs/examples/robots_widowx.yaml)
# Paths are relative to this file: ../../../shared/robots/ is ../shared/robots/ seen from the
# repository root (the Interbotix descriptions are not part of xembody; point this at your copy).
robots:
  - name: widowx_250                      # the name BridgeData V2's RLDS reader gives its episodes
    display: Trossen WidowX 250 6-DoF (Interbotix wx250s)
    urdf: package://interbotix_xsarm_descriptions/urdf_generated/wx250s.urdf
    packages:
      interbotix_xsarm_descriptions: ../../../shared/robots/interbotix_xsarm_descriptions
    arm_joints: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate]
    ee_link: wx250s/ee_gripper_link       # between the fingertips
    approach_axis: [1, 0, 0]              # the gripper points along the link's x axis
    gripper:
      type: parallel
      max_opening_m: 0.074
      joints: [left_finger, right_finger]
      closed: [0.015, -0.015]
      opened: [0.037, -0.037]
    control_rate_hz: 5                    # BridgeData V2 is recorded at 5 Hz
    action_convention: ee_delta
    ee_delta_scale: [0.03, 0.25]          # the action (m, rad per tick) that maps to +1
    approach_tolerance_deg: 60
    home_q: [0.0, -0.3, 0.6, 0.0, 1.2, 0.0]   # gripper above the table, pointing down and forward
    camera:                               # looking at the arm and the table from its front left
      width: 128
      height: 96
      fov_y_deg: 60
      rate_hz: 5
      eye: [0.85, 0.5, 0.5]
      target: [0.2, 0.0, 0.1]
