"""The key contract: the default tensordict keys of the planner, the gates and the gated planner.

:data:`DEFAULT_KEYS` maps each key's name to its default; it is the only
definition. A planner, a gate and :class:`~torchrl_aui.gated.GatedPlanner`
each hold the names they use (:func:`default_keys`) and rename them with
``set_keys(name=key)``; a name means the same entry everywhere, so
``GatedPlanner.set_keys`` renames it in the planner and the gate together.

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
``("plan", "elites")``                    ``[*B,K,H,A]``  iCEM's kept elites (its warm start)
``("gate", "replan")``                    ``[*B, 1]``     this step called the planner
``("gate", "score")``                     ``[*B, 1]``     the gate's statistic (NaN when not computed)
``("gate", "refresh")``                   ``[*B, 1]``     this step refreshed the kept plan (with a refresh)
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
PLAN_ELITES = ("plan", "elites")

GATE_REPLAN = ("gate", "replan")
GATE_SCORE = ("gate", "score")
GATE_REFRESH = ("gate", "refresh")
GATE_STEPS = ("gate", "steps_since_replan")
GATE_EPISODE_STEPS = ("gate", "episode", "steps")
GATE_EPISODE_REPLANS = ("gate", "episode", "replans")
GATE_EPISODE_FRESH_LOG = ("gate", "episode", "fresh_log")
GATE_EPISODE_FRESH = ("gate", "episode", "fresh")

DEFAULT_KEYS: dict = {
    "observation": OBSERVATION,
    "is_init": IS_INIT,
    "plan_action": PLAN_ACTION,
    "plan_step": PLAN_STEP,
    "plan_elites": PLAN_ELITES,
    "obs_loc": PLAN_OBS_LOC,
    "obs_scale": PLAN_OBS_SCALE,
    "obs_epistemic": PLAN_OBS_EPISTEMIC,
    "obs_aleatoric": PLAN_OBS_ALEATORIC,
    "obs_model_scale": PLAN_OBS_MODEL_SCALE,
    "reward_loc": PLAN_REWARD_LOC,
    "reward_scale": PLAN_REWARD_SCALE,
    "replan": GATE_REPLAN,
    "score": GATE_SCORE,
    "refresh": GATE_REFRESH,
    "steps": GATE_STEPS,
    "episode_steps": GATE_EPISODE_STEPS,
    "episode_replans": GATE_EPISODE_REPLANS,
    "episode_fresh_log": GATE_EPISODE_FRESH_LOG,
    "episode_fresh": GATE_EPISODE_FRESH,
}
"""Every key's name and its default, for ``set_keys`` of the planner, the gates and the gated planner."""


def default_keys(*names: str) -> dict:
    """A fresh ``{name: default key}`` map of ``names`` (a component's own copy, to rename).

    Examples:
        >>> from torchrl_aui.keys import default_keys
        >>> default_keys("observation", "plan_step")
        {'observation': 'observation', 'plan_step': ('plan', 'step')}
    """
    unknown = [n for n in names if n not in DEFAULT_KEYS]
    if unknown:
        raise KeyError(f"unknown key name(s) {unknown}; the contract's names: {sorted(DEFAULT_KEYS)}")
    return {n: DEFAULT_KEYS[n] for n in names}
