"""Forecasting splits of the real datasets: Argoverse 2 sensor logs and motion-forecasting
scenarios (``av2.py``), nuScenes keyframes (``nuscenes.py``). Their maps, tracks and sensors
are read by ``vmn.datasets``; these modules decide which frames train, pick the epoch and score.
"""
