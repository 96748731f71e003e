"""The drone interface's data types (`base`) and the real Tello adapter (`tello`).

The `Drone` port is in `collector.ports`; `collector.rig.make_drone` builds adapters by name (the
simulated Tello lives in `collector.sim.drone`).
"""
