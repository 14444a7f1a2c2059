# Defaults of the wta_pruner node, from its parameter table
# (wta_pruner/ros/parameters.py; `wta_pruner parameters` writes this
# file).
# Load with
#   ros2 run wta_pruner wta_pruner_node --ros-args --params-file config/wta_pruner.yaml
# or through launch/wta_pruner.launch.py.
wta_pruner:
  ros__parameters:
    # How each agent is pruned: greedy (the M modes of highest weight), nms (MTR
    # non-maximum suppression on final points at nms_distance_m), merge
    # (probability-weighted K-means of the modes, seeded by the NMS picks), aggregate
    # (MultiPath++/Wayformer aggregation: seeds covering the most probability mass within
    # nms_distance_m, then plain K-means, the largest cluster split to refill an empty
    # one), auto (the best of merge, nms, greedy whose predicted cost fits
    # latency_budget_ms). Range: greedy, nms, merge, aggregate, auto.
    selection: merge
    # M, the modes kept per agent. Agents with K <= M pass through sorted. Range: 1..1024.
    num_modes: 6
    # NMS threshold on final-waypoint distance, metres; a mode strictly closer than this
    # to a kept one is suppressed. Also seeds merge. Range: 0..1000.
    nms_distance_m: 2.5
    # NMS (and merge-seeding) distance for agent_type UNKNOWN, metres; negative:
    # nms_distance_m. Other agent_type values count as unknown. Range: -1..1000.
    nms_distance_unknown_m: -1.0
    # NMS (and merge-seeding) distance for agent_type VEHICLE, metres; negative:
    # nms_distance_m. Range: -1..1000.
    nms_distance_vehicle_m: -1.0
    # NMS (and merge-seeding) distance for agent_type PEDESTRIAN, metres; negative:
    # nms_distance_m. Range: -1..1000.
    nms_distance_pedestrian_m: -1.0
    # NMS (and merge-seeding) distance for agent_type CYCLIST, metres; negative:
    # nms_distance_m. Range: -1..1000.
    nms_distance_cyclist_m: -1.0
    # Drop kept modes whose renormalised probability is below this (never the most
    # probable one) and renormalise again; the output num_modes says how many are left. 0:
    # off. Range: 0..1.
    min_probability: 0.0
    # Most K-means iterations per message for merge. Range: 1..1000.
    merge_max_iterations: 10
    # The passes merge and aggregate run: numpy (no compiler loaded), or compiled (numba:
    # some 4.5x faster at 64 agents of K = 64, T = 80, and some 110 MB more resident
    # without an EM head, whose kernels load numba anyway); auto: compiled when the node
    # starts with em_head_path set, numpy otherwise. Decided at start: a head loaded later
    # changes nothing. Read only. Range: auto, numpy, compiled.
    merge_kernels: auto
    # Deadline per message, received to published, ms; 0: none. Under a budget a method
    # whose predicted cost does not fit falls back (merge, nms, greedy) and merge stops
    # between iterations when time runs out (docs/latency-budget.md). Range: 0..10000.
    latency_budget_ms: 0.0
    # Folder written by wta_pruner fit-em; empty: no rescoring. Validated on load; a bad
    # one is refused with the reason and the previous head stays.
    em_head_path: ''
    # Reject agents whose K, T or time step does not fit the EM head, instead of passing
    # them on with their own weights.
    strict: false
    # Agents pruned per message; the ones after these are rejected (too_many_agents).
    # Range: 1..100000.
    max_agents: 256
    # Largest K an agent may have; more is rejected (too_many_modes). Range: 1..100000.
    max_input_modes: 128
    # Largest K * T an agent may have; more is rejected (too_many_points). Range:
    # 1..10000000.
    max_mode_steps: 16384
    # Publish ~/output/markers (only built while somebody subscribes).
    publish_markers: true
    # What the node subscribes to: forecast_array (wta_pruner_msgs/ForecastArray on
    # ~/input/forecasts) or predicted_objects (autoware_perception_msgs/PredictedObjects
    # on ~/input/objects). Read only. Range: forecast_array, predicted_objects.
    input_type: forecast_array
    # What the node publishes: forecast_array (on ~/output/forecasts) or predicted_objects
    # (on ~/output/objects). Read only. Range: forecast_array, predicted_objects.
    output_type: forecast_array
    # Keep-last depth of the forecast and marker publications. Read only. Range: 1..1000.
    qos_depth: 1
    # Keep-last depth of the forecast subscription: inputs that may wait while one is
    # pruned. Inputs lost before the node took them count as messages_skipped. Read only.
    # Range: 1..1000.
    input_queue_depth: 3
    # Period of the /diagnostics report, seconds. Read only. Range: 0.05..60.
    diagnostics_period_s: 1.0
    # Reports in a row in which input came and nothing was published before /diagnostics
    # goes from WARN (from the first such report) to ERROR; the first output makes it OK.
    # Range: 1..100000.
    diagnostics_error_periods: 10
