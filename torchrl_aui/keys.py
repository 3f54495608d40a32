"""Default tensordict keys shared by the planner, the gates and the gated planner.

Every component accepts its own keys through ``set_keys``; these are only the
defaults, kept in one place so that a planner and a gate agree out of the box.

Shapes use ``*B`` for the batch dims, ``H`` for the plan horizon, ``O`` for the
observation size and ``A`` for the action size.

========================================  ==============  ===========================================
key                                       shape           meaning
========================================  ==============  ===========================================
``"observation"``                         ``[*B, O]``     the real state
``"action"``                              ``[*B, A]``     the action to execute now
``"is_init"``                             ``[*B, 1]``     set by ``InitTracker`` on the first step
``("plan", "action")``                    ``[*B, H, A]``  the optimised action sequence
``("plan", "obs", "loc")``                ``[*B, H, O]``  imagined next-state mean, per plan step
``("plan", "obs", "scale")``              ``[*B, H, O]``  its total std over particles
``("plan", "obs", "epistemic")``          ``[*B, H, O]``  std of the per-member means
``("plan", "obs", "aleatoric")``          ``[*B, H, O]``  within-member std
``("plan", "obs", "model_scale")``        ``[*B, H, O]``  the ensemble's own one-step std at that step
``("plan", "reward", "loc")``             ``[*B, H, 1]``  imagined reward mean, per plan step
``("plan", "reward", "scale")``           ``[*B, H, 1]``  its std over particles
``("plan", "step")``                      ``[*B, 1]``     index in the plan of the action executed now
``("gate", "replan")``                    ``[*B, 1]``     this step called the planner
``("gate", "score")``                     ``[*B, 1]``     the gate's statistic (NaN when not computed)
``("gate", "steps_since_replan")``        ``[*B, 1]``     actions of the previous plan executed before now
``("gate", "episode", "steps")``          ``[*B, 1]``     steps of this episode before now (a budget's)
``("gate", "episode", "replans")``        ``[*B, 1]``     replans of this episode before now (a budget's)
``("gate", "episode", "fresh_log")``      ``[*B, 1]``     sum of log scores of fresh plans so far (a budget's)
``("gate", "episode", "fresh")``          ``[*B, 1]``     how many (a budget's)
========================================  ==============  ===========================================

Entry ``k`` of a plan describes the transition caused by ``plan.action[k]``:
``plan.obs.loc[k]`` is the imagined state *after* that action.
"""

OBSERVATION = "observation"
ACTION = "action"
IS_INIT = "is_init"

PLAN_ACTION = ("plan", "action")
PLAN_OBS_LOC = ("plan", "obs", "loc")
PLAN_OBS_SCALE = ("plan", "obs", "scale")
PLAN_OBS_EPISTEMIC = ("plan", "obs", "epistemic")
PLAN_OBS_ALEATORIC = ("plan", "obs", "aleatoric")
PLAN_OBS_MODEL_SCALE = ("plan", "obs", "model_scale")
PLAN_REWARD_LOC = ("plan", "reward", "loc")
PLAN_REWARD_SCALE = ("plan", "reward", "scale")
PLAN_STEP = ("plan", "step")

GATE_REPLAN = ("gate", "replan")
GATE_SCORE = ("gate", "score")
GATE_STEPS = ("gate", "steps_since_replan")
GATE_EPISODE_STEPS = ("gate", "episode", "steps")
GATE_EPISODE_REPLANS = ("gate", "episode", "replans")
GATE_EPISODE_FRESH_LOG = ("gate", "episode", "fresh_log")
GATE_EPISODE_FRESH = ("gate", "episode", "fresh")
