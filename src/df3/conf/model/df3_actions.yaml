# Action-conditioned DF³ (df3.actions.forecaster, df3's extension): the paper's forecaster plus an ego-flow field
# that adds the flow of each step's action to MACF's warp. Needs data.actions=true (the vehicle files).
defaults:
  - df3
  - _self_

_target_: df3.actions.forecaster.ActionConditionedForecaster
action_scale: [2.0, 0.1]    # one unit of the field's input: metres of displacement, radians of heading change per step
