"""The lab: the paper's experiments, diagnostics of runs, report templates and plots.

It may import every other package of pigps; none of them imports it.
"""
