"""sim: highway-env scenes, their ground-truth maps, traffic and synthetic sensors.

Pipeline of one scene (``sim.scene.generate_scene``):
``roads`` (stock highway-env scenes or a seeded procedural network) ->
``static_map`` (world frame: lanes, de-duplicated paint, crossings, drivable
area, clutter) -> ``traffic`` (IDM/MOBIL vehicles and pedestrians at 10 Hz) ->
per keyframe ``gt_map`` (ego-frame VectorMap), ``lidar`` and ``camera``
(via the ``raster`` ground model) -> one shard. ``viz`` draws a frame.
The reader is ``vmn.datasets.open_dataset`` (vmn never imports sim).
"""
import gymnasium

# `import sim` makes `gymnasium.make("vmnbench/MapClosedLoop-v0")` work, as `import highway_env`
# does for highway-env's own; the entry point is a string, so the environment's module (and
# highway-env) load only when one is made.
gymnasium.register("vmnbench/MapClosedLoop-v0", entry_point="sim.closedloop.env:MapClosedLoopEnv")
