"""EFILN core: the physics, the network, the bundle format and the solver.

Both halves of the project import this package: `training/` (offline, layout
+ preset -> bundle) and `service/` (online, bundle -> HTTP answers).
"""

__version__ = "0.1.0"
