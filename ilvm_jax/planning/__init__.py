"""Sampling-based ego motion planning on forecast scene samples (paper "Motion Planning
Results", Table 3): candidate ego trajectories from the map raster (`candidates`), their
costs against S forecast samples (`costs`), the argmin planner (`planner`) and the
open-loop evaluation against the logged future (`open_loop`)."""
from ilvm_jax.planning.candidates import (Candidates, build_candidates, make_road_map,
                                          speed_profiles, trace_paths)
from ilvm_jax.planning.costs import candidate_costs
from ilvm_jax.planning.open_loop import (Forecast, evaluate_planner, plan_scene,
                                         planning_table, reference_forecasts)
from ilvm_jax.planning.planner import Plan, plan
