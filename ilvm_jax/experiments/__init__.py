r"""Experiment suites: ILVM vs baselines (Table 1), ablations M1-M5 (Table 4), the beta sweep,
motion planning on the forecasts (Table 3).

    python -m ilvm_jax.experiments --suite table1|ablations|beta|planning|all --workdir W \
        [--config configs/default.py] [--config.train.num_steps=600 ...]

Protocol (the CPU version of the paper's "all baselines share the same backbone and actor
features"); one module per stage, resumable (`runner`):

1. data (`e2e`):  `generate.ensure_dataset(config.data)` (SUMO scenes, generated once; splits
   by network) and its sizes.
2. e2e (`e2e`):   ILVM trained END TO END (`train_loop.train_and_evaluate`) into W/ilvm_e2e
   and evaluated with `eval_lib.evaluate`.
3. cache (`cache`): its parameters frozen, actor features pooled once per scene into
   W/cache/{split}.npz (`ActorFeatureCache`): at the ground-truth boxes for train / val /
   test, and for test also at the detections above the recall-point threshold.
4. heads (`heads`): every forecasting head (`ilvm_jax.heads.make_head`) trained on the train
   cache; W/heads/RUN.msgpack and RUN.json.
5. eval (`evaluation`): every run's S = `experiments.num_samples` scene samples of the test
   cache scored on the detections' true positives and on the ground-truth boxes, with the
   reference rows constant_velocity and ground_truth; W/eval/RUN.json.
6. planning (`planning`; suites planning and all): the ego planner on the table1 runs'
   S = `planning.num_samples` samples in both perception modes, and on reference
   forecasters; W/planning/NAME.json.
7. report (`report`, `tables`): W/results/{suite}.md, samples_RUN.png, planning.md,
   planning_RUN.png and summary.json (summary_planning.json for suite planning).

Choices where the paper is silent (or the CPU forces them): heads are trained on frozen,
cached features of the end-to-end ILVM instead of each end to end with its own backbone, so
baselines and ablations see exactly the same actor features (only ILVM is also reported
trained end to end); all runs use the same sampling keys per test batch (common random
numbers); the beta sweep's run at beta == train.beta is the 'ilvm' run itself.
"""
from ilvm_jax.experiments.cache import ActorFeatureCache, ActorBoxes, load_cache
from ilvm_jax.experiments.e2e import e2e_model_and_params
from ilvm_jax.experiments.heads import head_path, init_head, load_head, make_head
from ilvm_jax.experiments.planning import mode_forecast, planning_path, planning_scene
from ilvm_jax.experiments.runner import main, run_experiments
from ilvm_jax.experiments.suites import (E2E_RUN, MODES, SUITES, planning_runs, scr_key,
                                         suite_runs, validate_experiments_config,
                                         validate_planning_config)
from ilvm_jax.experiments.tables import PLANNING_REFERENCES

__all__ = ["ActorBoxes", "ActorFeatureCache", "E2E_RUN", "MODES", "PLANNING_REFERENCES",
           "SUITES", "e2e_model_and_params", "head_path", "init_head", "load_cache",
           "load_head", "main", "make_head", "mode_forecast", "planning_path",
           "planning_runs", "planning_scene", "run_experiments", "scr_key", "suite_runs",
           "validate_experiments_config", "validate_planning_config"]
