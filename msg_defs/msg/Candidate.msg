# One candidate command sequence scored by the MPC ranking node.
# Rank 0 is the best (lowest total cost).
uint32 rank
# Total cost (dimensionless, lower is better) = sum of cost_values.
float64 cost
# Names and values of the cost terms that make up `cost`, e.g.
#   ["goal_target", "goal_gripper", "effort", "smoothness"]
string[] cost_names
float64[] cost_values
# Where this candidate came from: "current", "warm_start", "primitive:<name>", "sample",
# "cem", ...
string source
# Row-major float32 matrix [horizon, len(channel_names)] of normalised commands in
# [-1, 1]; row k is the command applied at planned_from + k * step_dt.
float32[] commands
