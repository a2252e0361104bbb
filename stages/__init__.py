"""Science of elastomap: one module (or subpackage) per stage, the FEM core and the identifiers.

Stages are pure functions on arrays and dataclasses: no file I/O, no printing.
"""
