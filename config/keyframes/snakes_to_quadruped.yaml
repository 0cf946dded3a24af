# Two snakes lying side by side, joined at their centre links (snake_b parallel at +y of
# snake_a, see requbis_ros.core.quadruped) -> the quadruped standing on its four feet in
# the creep gait's start pose (creep.home_pose()). Angles in degrees, joint_0..6 per
# snake; snake_b's yaw joints (2, 4) mirror snake_a's, its pitch joints are equal.
# Signs: a positive knee (1, 5) or ankle (0, 6) turns that leg down.
# Checked with requbis_ros.core.quadruped.check_sequence (limits, speed, margin on four
# feet, torques) and played in the DIRECT world (requbis_sim.quadruped_runner).
# Changes from the lab's: the paper gives no angles for this transition; the legs turn
# out sideways while the snakes still lie flat (the two hips of a snake turn opposite
# ways, so the drag on the floor cancels), then the ankles and knees push the body up in
# one move; the spine servos (joint_3) stay at 0 throughout, as in the lab's gait.
name: snakes_to_quadruped
interpolation: linear
keyframes:
  - note: lying straight, joined
    duration: 0.5
    stance: lying
    angles_deg:
      snake_a: [0, 0, 0, 0, 0, 0, 0]
      snake_b: [0, 0, 0, 0, 0, 0, 0]
  - note: hips turn the four legs out sideways on the floor (the gait's hip angles)
    duration: 3.0
    angles_deg:
      snake_a: [0, 0, -66.0, 0, -83.7, 0, 0]
      snake_b: [0, 0, 66.0, 0, 83.7, 0, 0]
  - note: ankles and knees push the body up onto the four foot posts (creep home pose)
    duration: 4.0
    stance: four_feet
    angles_deg:
      snake_a: [71.5, -13.7, -66.0, 0, -83.7, -19.4, 86.8]
      snake_b: [71.5, -13.7, 66.0, 0, 83.7, -19.4, 86.8]
