# Forecasts of all agents of one scene at one instant.
#
# header.stamp: the time the forecasts start from (step 0 of every agent); the pruner
# copies the input header unchanged so a planner can measure end-to-end latency.
# header.frame_id: the frame of every position and pose below.
std_msgs/Header header

AgentForecast[] agents

# Empty on input. On output, the method that produced this message, with any rescoring
# or fallback applied, for example "nms(2.5m)" or "merge(4 it)".
string selection
