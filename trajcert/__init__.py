"""trajcert, the application: command line, run store, configs, seeds, studies and reports.

The library packages (``trajectories``, ``smoothing``, ``attacks``, ``certify``) never import
this package (DESIGN 1); it composes them into commands, studies and reports.
"""
