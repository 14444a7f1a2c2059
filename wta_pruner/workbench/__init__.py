"""
The offline workbench: the research tools around the pruner, never run by the node.

The reference forecaster and its datasets, the demo simulation and the paper's toy
example, fitting the EM head, and one evaluation module (metrics, the WTA diagnostics,
bootstrap intervals).
"""
