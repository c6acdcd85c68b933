"""What every base planner service shares (the MPC and `irmpc service planner`), below both of them:

* `dynamics`: the base models (the unicycle; the omni base, holonomic), discretized, their Jacobians, and
  `base_model(kind)`, the one of a robot base kind;
* `horizon`: the EE horizon (`EeHorizon`), its messages and the last few by stamp (`HorizonBook`);
* `irm_guide`: `IrmGuide`, what the IRM tells a planner per tick, `BackendIrm` (an IRM backend → guide,
  with the Gaussian-weighted centroid; the irm service computes the same) and `AnalyticIrm`;
* `qp`: the QP as a value (`QpProblem`), its solution that checks itself (`QpSolution`: KKT residuals,
  duality gap), `ProxQpSolver` (kept warm; the MPC's and the whole-body planner's warm-start modes) and
  the qpsolvers cross-check; a failed solve raises `QpSolveError`;
* `shell`: `PlannerShell`, the bus plumbing around a planning core;
* `errors`: `PlanningError`, the root of the MPC's and the planner's errors.
"""
