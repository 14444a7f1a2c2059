# Observed states of the tracked agents at one instant: the ground-truth source in logs.
#
# header.stamp: the observation time; header.frame_id: the frame of every position.
# All arrays are indexed by agent: entry i of each belongs to agent_ids[i].
std_msgs/Header header

# N track identifiers, matching AgentForecast.agent_id.
string[] agent_ids
# Empty, or N values, AgentForecast agent type constants (UNKNOWN, VEHICLE, ...).
uint8[] agent_types
# N*2 values [x, y] per agent, metres in header.frame_id (float64: map coordinates of
# millions of metres lose nothing).
float64[] positions
# Empty, or N*2 values [vx, vy] per agent, metres per second in header.frame_id.
float32[] velocities
# Empty, or N values, heading in radians in header.frame_id (counter-clockwise from x).
float32[] headings
