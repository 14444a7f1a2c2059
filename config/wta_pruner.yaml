# Defaults of the wta_pruner node; load with
#   ros2 run wta_pruner wta_pruner_node --ros-args --params-file config/wta_pruner.yaml
# or through launch/wta_pruner.launch.py.
wta_pruner:
  ros__parameters:
    # greedy | nms | merge | auto (best that fits latency_budget_ms)
    selection: merge
    # M, modes kept per agent
    num_modes: 6
    # NMS threshold on final-waypoint distance (m); also seeds merge
    nms_distance_m: 2.5
    # per agent_type overrides (m); negative: nms_distance_m
    nms_distance_unknown_m: -1.0
    nms_distance_vehicle_m: -1.0
    nms_distance_pedestrian_m: -1.0
    nms_distance_cyclist_m: -1.0
    # drop kept modes below this renormalised probability (never the top one); 0: off
    min_probability: 0.0
    # most K-means iterations per message for merge
    merge_max_iterations: 10
    # deadline per message, received to published (ms); 0: none. Falls back
    # merge -> nms -> greedy when the predicted cost does not fit
    latency_budget_ms: 0.0
    # EM probability head from wta_pruner fit-em; empty: no rescoring
    em_head_path: ''
    # reject agents whose K, T or time step does not fit the head (else: passed
    # on unrescored)
    strict: false
    # per-message limits; agents beyond them are rejected and counted
    max_agents: 256
    max_input_modes: 128
    # K * T of one agent
    max_mode_steps: 16384
    # publish ~/output/markers (built only while somebody subscribes)
    publish_markers: true
    # forecast_array (wta_pruner_msgs/ForecastArray on ~/input/forecasts) or
    # predicted_objects (autoware_perception_msgs/PredictedObjects on ~/input/objects)
    input_type: forecast_array
    # forecast_array (~/output/forecasts) or predicted_objects (~/output/objects)
    output_type: forecast_array
    # keep-last depth of the forecast and marker publications (read only)
    qos_depth: 1
    # keep-last depth of the forecast subscription: inputs that may wait while one
    # is pruned; overwritten ones count as messages_skipped (read only)
    input_queue_depth: 3
    # /diagnostics period, seconds (read only)
    diagnostics_period_s: 1.0
