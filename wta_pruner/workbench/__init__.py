"""
The offline workbench: the research tools around the pruner, never run by the node.

The reference forecaster and its datasets, the demo simulation and the paper's toy
example, the EM head as a torch module and its fitting, converting checkpoints of the
old torch format, and one evaluation module (metrics, the WTA diagnostics,
bootstrap intervals).
"""
