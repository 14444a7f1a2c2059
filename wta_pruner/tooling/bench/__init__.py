"""
The benchmark (``wta_pruner bench``): how fast the selection kernels and the node are, measured.

``wta_pruner bench [--quick] [--out FILE]`` runs three parts in one process, one after
the other, so that ratios within a run are comparable on a noisy machine:

1. Kernels: greedy, NMS, merge and EM-head rescoring on N agents (1, 16, 64, 256),
   K = 64, T (12, 80), with covariances, against a plain per-agent implementation of
   the same algorithm (here, checked to give the same answer) and against a memory
   copy of the same input bytes. Each repeat times the three in turn; a second
   pass times each in a burst of calls, warm, as timeit would.
2. Node: the node's own processing time per message (serialized message in to
   published, :meth:`WtaPrunerNode.process_serialized`, in this process) beside the
   bare ROS cost of the same message: deserialize, convert every array with
   ``np.frombuffer``, build an M-mode output of the first modes and serialize it.
   Messages alternate between the two, each after an idle pause as in a stream, N = 64,
   K = 64, T = 80 with covariances; one variant runs ``auto`` under a budget.
3. Pipeline: the installed node started as ``ros2 run`` would, a publisher here at
   10 Hz and then at rising rates until one drops a message, 64 agents, with the EM
   head; end-to-end latency from the input header stamp to the receipt of the output
   by a planner-side subscriber here, and the node's resident memory; then a long run
   at 20 Hz (``--sustain-seconds``), and 20 Hz with ``auto`` under a budget, set on the
   running node. Where a message was lost shows in the node's own counts: taken by
   the node or not, published or not.

Everything stays on this machine, on a ROS domain of its own: DDS discovery on
localhost, or with ``--transport large-shm`` shared memory only. The synthetic
forecasts are clustered like a forecaster's (four behaviours over-segmented into 64).
"""
