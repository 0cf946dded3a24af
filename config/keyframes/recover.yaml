# Recovery from a fault: lie down straight from wherever the snake is (the mode manager's
# ``recover`` transition). One keyframe, all joints to 0, slowly: from the worst pose
# (every joint at its 110 deg limit) the peak speed is 1.92 rad / 4 s x 1.5 (smoothstep)
# = 0.72 rad/s, 12 % of the servos' no-load speed. No stance: the model's margin is not
# checked (after a fall there is no stance to check); the limits and the speed are.
name: recover
interpolation: smoothstep
keyframes:
  - note: straight, lying
    duration: 4.0
    stance: lying
    angles_deg: [0, 0, 0, 0, 0, 0, 0]
