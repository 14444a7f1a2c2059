# Multi-modal trajectory forecast of one agent.
#
# Frame and time come from the enclosing ForecastArray header: current_pose is in
# header.frame_id (float64, so map coordinates of millions of metres lose nothing), every
# mode's steps are float32 offsets from current_pose.position along that frame's x and y
# axes, and step s (1-based) of every mode lies s * time_step after header.stamp. Step 0
# (the agent now) is not repeated in offsets; it is current_pose.
#
# To fill it from positions p (K, T, 2) in the frame, in float64:
#   offsets = p - [current_pose.position.x, current_pose.position.y], then to float32.
# To read it back: p = [current_pose.position.x, current_pose.position.y] + offsets, in
# float64. float32 offsets keep micrometres within 10 m and 8 mm at 100 km.

uint8 UNKNOWN=0
uint8 VEHICLE=1
uint8 PEDESTRIAN=2
uint8 CYCLIST=3

# Track identifier, unique within one ForecastArray.
string agent_id
# One of the constants above.
uint8 agent_type
# The agent at header.stamp, in header.frame_id (metres; orientation = heading).
geometry_msgs/Pose current_pose

# K, the number of modes (candidate futures).
uint32 num_modes
# T, the number of future steps in every mode.
uint32 num_steps
# Time between two consecutive steps.
builtin_interfaces/Duration time_step

# K*T*2 values, row-major [mode][step][dx, dy]: metres along header.frame_id's x and y
# axes, from current_pose.position (not from the frame's origin).
float32[] offsets
# Empty, or K*T*3 values, row-major [mode][step][sigma_x, sigma_y, rho]: standard
# deviations in metres along the frame's x and y axes and their correlation in (-1, 1).
float32[] covariances
# K mixture weights, one per mode, >= 0. On input they need not sum to 1; the pruner's
# output is sorted by weight (highest first) and sums to 1.
float32[] probabilities
