# The quadruped standing in the creep gait's home pose -> both snakes lying straight side
# by side, still joined (detach afterwards). snakes_to_quadruped played backwards; angles
# in degrees, joint_0..6 per snake (conventions in snakes_to_quadruped.yaml).
name: quadruped_to_snakes
interpolation: linear
keyframes:
  - note: the standing quadruped (creep home pose)
    duration: 0.5
    stance: four_feet
    angles_deg:
      snake_a: [71.5, -13.7, -66.0, 0, -83.7, -19.4, 86.8]
      snake_b: [71.5, -13.7, 66.0, 0, 83.7, -19.4, 86.8]
  - note: ankles and knees open, the body comes down onto the floor
    duration: 4.0
    stance: lying
    angles_deg:
      snake_a: [0, 0, -66.0, 0, -83.7, 0, 0]
      snake_b: [0, 0, 66.0, 0, 83.7, 0, 0]
  - note: hips bring the legs back in line, both snakes straight
    duration: 3.0
    angles_deg:
      snake_a: [0, 0, 0, 0, 0, 0, 0]
      snake_b: [0, 0, 0, 0, 0, 0, 0]
