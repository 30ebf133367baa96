"""Physics shared by the stages: geometry, gas properties, the papers' closed forms.

Pure functions on numpy arrays, SI units in names or docstrings, vectorised over cycles.
"""
