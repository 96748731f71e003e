"""The collection mission: fly every grid point, hold, capture CSI, save, go on.

`machine` (the state machine, `Mission`, `State`), `settings` (`MissionSettings`, `MissionAborted`),
`step` (one control period: observe, estimate, command through the guard, log), `capture` (how one point is
captured: retries, re-captures, what is recorded missing), `landing` (bringing the drone down whatever
happens), `report` (`MissionStats` and the summary in meta.json). Import from the module that defines a name.
"""
