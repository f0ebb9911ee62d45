"""A frontier-exploration planner (paper §IV.D) for the harness: OctoMap, frontiers, A*, a
smoothing spline and a spline pursuit. Harness code only: ``companion`` (the guard) and the
shim's core never import it."""

from sitl_shim.harness.explorer.explorer import ExplorerConfig, FrontierExplorer

__all__ = ["ExplorerConfig", "FrontierExplorer"]
