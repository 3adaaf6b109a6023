"""The trained policy as a robot uses it: raw frames, instruction text and joint state in, the action
chunk in the robot's units out.

* ``encoders``: the frozen encoders built from the copies inside an MLflow model folder;
* ``observation``: one robot observation (raw row) -> the feature row the policy engine reads, exactly
  as training computes it;
* ``robot_model``: the MLflow pyfunc loader of the logged model (``models.ravla.pyfunc.log_policy_model``)
  and its in-process form ``RobotPolicy``;
* ``lerobot_policy``: ``XembodyPolicy``, the LeRobot-style face (``select_action`` / ``reset``).
"""
