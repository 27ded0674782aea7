"""Closed loop: a planner driving on the map under test in highway-env, scored like nuPlan."""
