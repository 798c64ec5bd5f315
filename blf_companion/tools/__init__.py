"""Development and fleet tools that run on the ground, never on a drone: ``blf-fleet`` (launcher,
offline simulator, campaign-style sweeps, reports). They may import ``sim_plant``; nothing on the
drone's side (the control core, the flight logic, the link, the bus, the companion process)
imports them, so the dependencies run one way: core <- sim_plant <- tools.
"""
