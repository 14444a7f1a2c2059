"""
The online pruner: everything the node runs on a message, as plain arrays, no ROS.

:mod:`.methods` registers the selection methods, :mod:`.selection` holds their kernels,
:mod:`.validation` the input checks, :mod:`.em_head` the EM probability head's inference
(its file: :mod:`.checkpoint`), :mod:`.budget` the latency budget, and :mod:`.pipeline`
puts them together: ``prune(batch, config, ...)``, one message's agents in, the kept
modes out. numpy and numba only (:mod:`.kernel_cache`: where the compiled kernels are
kept); nothing here imports torch or the workbench.
"""
